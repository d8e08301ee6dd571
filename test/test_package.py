"""The ament_python package layout that `ros2 run esd_ros <node>` relies on."""

from __future__ import annotations

import ast
import configparser
from importlib import metadata
import xml.etree.ElementTree as ElementTree

from conftest import REPO_ROOT

from esd_ros.contract.registry import NODE_NAMES

# The node registry is the one list: setup.py, the launcher, the launch file and params.yaml
# follow it (this file checks the last three against it).
NODE_EXECUTABLES = set(NODE_NAMES)
assert NODE_EXECUTABLES == {'planner', 'safety_filter', 'velocity_controller', 'endoscope_plant',
                            'recorder'}



def _imported_ros_packages() -> set[str]:
    packages = set()
    for path in (REPO_ROOT / 'esd_ros').rglob('*.py'):
        for node in ast.walk(ast.parse(path.read_text(encoding='utf-8'))):
            if isinstance(node, ast.ImportFrom) and node.module:
                parts = node.module.split('.')
                if len(parts) == 2 and parts[1] in ('msg', 'srv') or parts[0] == 'rclpy':
                    packages.add(parts[0])
    return packages


def test_package_xml_declares_every_ros_dependency() -> None:
    """Declare format 3, ament_python and an exec_depend for every ROS package imported."""
    root = ElementTree.parse(REPO_ROOT / 'package.xml').getroot()
    assert root.get('format') == '3'
    assert root.findtext('name') == 'esd_ros'
    assert root.find('export/build_type').text == 'ament_python'
    exec_depends = {element.text for element in root.findall('exec_depend')}
    missing = _imported_ros_packages() - exec_depends
    assert not missing, f'package.xml lacks exec_depend for {sorted(missing)}'


def test_setup_cfg_installs_scripts_where_ros2_run_looks() -> None:
    """Install the executables to lib/esd_ros, where `ros2 run` finds them."""
    config = configparser.ConfigParser()
    config.read(REPO_ROOT / 'setup.cfg')
    assert config['install']['install_scripts'] == '$base/lib/esd_ros'
    assert config['develop']['script_dir'] == '$base/lib/esd_ros'
    assert (REPO_ROOT / 'resource' / 'esd_ros').is_file()


def test_console_scripts_cover_every_node_and_esd() -> None:
    """Provide one console script per node plus `esd`, each pointing at a main()."""
    scripts = {
        entry.name: entry.value
        for entry in metadata.distribution('esd_ros').entry_points
        if entry.group == 'console_scripts'
    }
    assert set(scripts) == NODE_EXECUTABLES | {'esd'}
    for name in NODE_EXECUTABLES:
        assert scripts[name] == f'esd_ros.ros.nodes.{name}:main'
    for value in scripts.values():
        module, function = value.split(':')
        assert callable(getattr(__import__(module, fromlist=[function]), function))


def test_data_files_cover_config_scenarios_and_urdf() -> None:
    """Ship params.yaml, the four scenarios and the URDF (what data_files globs)."""
    assert (REPO_ROOT / 'config' / 'params.yaml').is_file()
    scenarios = sorted(path.stem for path in (REPO_ROOT / 'config' / 'scenarios').glob('*.yaml'))
    assert scenarios == ['scenario1', 'scenario2', 'scenario3', 'scenario4']
    assert (REPO_ROOT / 'urdf' / 'esd_endoscope.urdf').is_file()
    setup_source = (REPO_ROOT / 'setup.py').read_text(encoding='utf-8')
    for pattern in ("'config/*.yaml'", "'config/scenarios/*.yaml'", "'urdf/*.urdf'",
                    "'resource/' + PACKAGE_NAME"):
        assert pattern in setup_source


def test_params_file_has_one_block_per_node() -> None:
    """Give config/params.yaml a ros__parameters block for each node executable."""
    import yaml

    params = yaml.safe_load((REPO_ROOT / 'config' / 'params.yaml').read_text())
    assert set(params) == NODE_EXECUTABLES
    assert all('ros__parameters' in block for block in params.values())
