"""The ament_python package layout that `ros2 run esd_ros <node>` relies on."""

from __future__ import annotations

import ast
import configparser
from importlib import metadata
import os
from pathlib import Path
import re
import runpy
import shutil
import subprocess
import sys
from typing import Any
import xml.etree.ElementTree as ElementTree

from catkin_pkg.package import Package, parse_package
from conftest import REPO_ROOT
import pytest
import setuptools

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

    from esd_ros.core.resources import ANY_NAMESPACE_PREFIX

    params = yaml.safe_load((REPO_ROOT / 'config' / 'params.yaml').read_text())
    # Keyed /**/<node>: the blocks apply in any namespace.
    assert set(params) == {f'{ANY_NAMESPACE_PREFIX}{name}' for name in NODE_EXECUTABLES}
    assert all('ros__parameters' in block for block in params.values())


# --- package.xml as rosdep reads it, and the Python dependencies behind it ----------------------

ROSDEP_KEYS_FILE = REPO_ROOT / 'test' / 'data' / 'rosdep_keys.txt'
ROS2_DOC = REPO_ROOT / 'docs' / 'ros2.md'
ROS_PACKAGE = 'ros'     # a ROS package: its rosdep key is its name, its PyPI wheel ros-<name>


class NoKey:
    """rosdistro has no rosdep key for it: package.xml and docs/ros2.md say `pip install` it."""


class Optional:
    """Imported behind `except ImportError`: a setup.py extra and a test_depend, not a run one."""


# Every third-party module esd_ros/ or test/ imports: (rosdep key, or ROS_PACKAGE, NoKey or
# Optional; its pip distribution). A new import fails the tests below until it is classified
# here and declared. pydantic_core and mpl_toolkits come with pydantic (which pins it exactly)
# and matplotlib (which ships it).
PYTHON_DEPENDENCIES: dict[str, tuple[Any, str]] = {
    'numpy': ('python3-numpy', 'numpy'),
    'scipy': ('python3-scipy', 'scipy'),
    'yaml': ('python3-yaml', 'PyYAML'),
    'pydantic': ('python3-pydantic', 'pydantic'),
    'pydantic_core': ('python3-pydantic', 'pydantic'),
    'matplotlib': ('python3-matplotlib', 'matplotlib'),
    'mpl_toolkits': ('python3-matplotlib', 'matplotlib'),
    'rosbags': ('python3-rosbags-pip', 'rosbags'),
    'osqp': (NoKey, 'osqp'),
    'mcap': (NoKey, 'mcap'),
    'zstandard': (NoKey, 'zstandard'),
    'lz4': (NoKey, 'lz4'),
    'quadprog': (Optional, 'quadprog'),
    'rclpy': (ROS_PACKAGE, 'ros-rclpy'),
    'builtin_interfaces': (ROS_PACKAGE, 'ros-builtin-interfaces'),
    'rcl_interfaces': (ROS_PACKAGE, 'ros-rcl-interfaces'),
    'std_msgs': (ROS_PACKAGE, 'ros-std-msgs'),
    'geometry_msgs': (ROS_PACKAGE, 'ros-geometry-msgs'),
    'sensor_msgs': (ROS_PACKAGE, 'ros-sensor-msgs'),
    'nav_msgs': (ROS_PACKAGE, 'ros-nav-msgs'),
    'visualization_msgs': (ROS_PACKAGE, 'ros-visualization-msgs'),
    'diagnostic_msgs': (ROS_PACKAGE, 'ros-diagnostic-msgs'),
    'rosgraph_msgs': (ROS_PACKAGE, 'ros-rosgraph-msgs'),
}
# Third-party modules esd_ros imports in one module only, the pytest plugin (relative path).
PLUGIN_ONLY_IMPORTS = {'pytest': 'esd_ros/testing/plugin.py'}
# Imported by test/ only: (rosdep key; its pip distribution, in the 'test' extra or required).
TEST_DEPENDENCIES: dict[str, tuple[Any, str]] = {
    'pytest': ('python3-pytest', 'pytest'),
    'hypothesis': ('python3-hypothesis', 'hypothesis'),
    'jsonschema': ('python3-jsonschema', 'jsonschema'),
    'pinocchio': ('pinocchio', 'pin'),
    'catkin_pkg': ('python3-catkin-pkg-modules', 'catkin_pkg'),
    'setuptools': ('python3-setuptools', 'setuptools'),     # this file runs setup.py
}
# Imported by launch/*.launch.py: ROS packages with no PyPI wheel (a ROS 2 install brings them).
LAUNCH_DEPENDENCIES = {'ament_index_python', 'launch', 'launch_ros'}


def _known_rosdep_keys() -> set[str]:
    lines = ROSDEP_KEYS_FILE.read_text(encoding='utf-8').splitlines()
    return {line.strip() for line in lines if line.strip() and not line.startswith('#')}


def _third_party_imports(directory: Path) -> dict[str, set[str]]:
    """
    Find the third-party modules imported under a directory.

    :param directory: searched recursively.
    :return: each top-level module that is neither the standard library, esd_ros nor a module of
        that directory -> the files importing it.
    """
    local = {path.stem for path in directory.glob('*.py')}
    found: dict[str, set[str]] = {}
    for path in directory.rglob('*.py'):
        for node in ast.walk(ast.parse(path.read_text(encoding='utf-8'))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split('.')[0]
                if top not in sys.stdlib_module_names and top != 'esd_ros' and top not in local:
                    found.setdefault(top, set()).add(str(path.relative_to(REPO_ROOT)))
    return found


def _requirement_names(requirements: list[str]) -> set[str]:
    """:return: the normalised distribution names of pip requirement strings."""
    return {re.split(r'[\s<>=!~;\[]', text, maxsplit=1)[0].lower().replace('_', '-')
            for text in requirements}


def _normalised(name: str) -> str:
    return name.lower().replace('_', '-')


@pytest.fixture(scope='module')
def package() -> Package:
    """package.xml parsed by catkin_pkg, as rosdep and colcon parse it."""
    return parse_package(str(REPO_ROOT / 'package.xml'))


@pytest.fixture(scope='module')
def setup_arguments() -> dict[str, Any]:
    """Capture the keyword arguments setup.py passes to setup() outside a ROS install."""
    captured: dict[str, Any] = {}
    saved_setup = setuptools.setup
    saved_environment = {name: os.environ.pop(name, None)
                         for name in ('AMENT_PREFIX_PATH', 'ESD_ROS_SYSTEM_ROS')}
    setuptools.setup = lambda **arguments: captured.update(arguments)
    saved_directory = os.getcwd()
    try:
        os.chdir(REPO_ROOT)     # setup.py globs its data files relative to its directory
        runpy.run_path(str(REPO_ROOT / 'setup.py'), run_name='__main__')
    finally:
        os.chdir(saved_directory)
        setuptools.setup = saved_setup
        os.environ.update({name: value for name, value in saved_environment.items()
                           if value is not None})
    return captured


def _run_depends(package: Package) -> set[str]:
    return {dependency.name for dependency in package.exec_depends}


def _package_xml_comments() -> str:
    text = (REPO_ROOT / 'package.xml').read_text(encoding='utf-8')
    return ' '.join(re.findall(r'<!--(.*?)-->', text, flags=re.DOTALL))


def test_package_xml_is_format_3_and_valid(package: Package) -> None:
    """Parse package.xml with catkin_pkg: format 3, ament_python, and catkin_pkg's validation."""
    assert package.package_format == 3
    assert package.name == 'esd_ros'
    package.validate()      # raises InvalidPackage (missing maintainer, bad version, ...)
    assert [export.content for export in package.exports if export.tagname == 'build_type'] == [
        'ament_python']


def test_every_depend_is_a_known_rosdep_key(package: Package) -> None:
    """Accept only keys rosdistro defines (test/data/rosdep_keys.txt names its commit)."""
    keys = _known_rosdep_keys()
    assert 'rclpy' in keys and 'python3-numpy' in keys     # the file was read
    dependencies = (package.build_depends + package.buildtool_depends
                    + package.build_export_depends + package.buildtool_export_depends
                    + package.exec_depends + package.test_depends + package.doc_depends)
    unknown = sorted({dependency.name for dependency in dependencies} - keys)
    assert not unknown, f'package.xml depends on keys rosdistro does not define: {unknown}'
    # ament_lint_auto runs linters from CMake: an ament_python package never calls it.
    assert 'ament_lint_auto' not in {dependency.name for dependency in dependencies}


def test_every_third_party_import_has_a_run_depend_and_a_requirement(
        package: Package, setup_arguments: dict[str, Any]) -> None:
    """Give each module esd_ros/ imports an exec_depend and a setup.py requirement."""
    imports = _third_party_imports(REPO_ROOT / 'esd_ros')
    # The pytest plugin (loaded by pytest only, through its pytest11 entry point) imports
    # pytest: a test dependency, in that one module.
    for module, plugin_file in PLUGIN_ONLY_IMPORTS.items():
        files = imports.pop(module, set())
        assert {Path(file).as_posix() for file in files} <= {plugin_file}, (
            f'{module} is imported outside {plugin_file}: {sorted(files)}')
        key, distribution = TEST_DEPENDENCIES[module]
        assert _normalised(distribution) in _requirement_names(
            setup_arguments['extras_require']['test']), f'{distribution} not in the test extra'
        assert key in {dependency.name for dependency in package.test_depends}, key
    unclassified = {name: sorted(files) for name, files in imports.items()
                    if name not in PYTHON_DEPENDENCIES}
    assert not unclassified, f'classify these imports in PYTHON_DEPENDENCIES: {unclassified}'
    run_depends = _run_depends(package)
    test_depends = {dependency.name for dependency in package.test_depends}
    install_requires = _requirement_names(setup_arguments['install_requires'])
    extras = {name: _requirement_names(requirements)
              for name, requirements in setup_arguments['extras_require'].items()}
    comments = _package_xml_comments()
    ros2_doc = ROS2_DOC.read_text(encoding='utf-8')
    problems = []
    for module in sorted(imports):
        key, distribution = PYTHON_DEPENDENCIES[module]
        if key is Optional:
            if _normalised(distribution) not in extras['test']:
                problems.append(f'{module}: {distribution} not in the test extra')
            if f'{distribution}-pip' not in test_depends:
                problems.append(f'{module}: no test_depend {distribution}-pip')
            continue
        if _normalised(distribution) not in install_requires:
            problems.append(f'{module}: {distribution} not in install_requires')
        if key is NoKey:
            if not re.search(rf"pip install .*'{distribution}\b", comments):
                problems.append(f'{module}: no package.xml comment saying pip install it')
            if not re.search(rf"pip install .*'{distribution}\b", ros2_doc):
                problems.append(f'{module}: docs/ros2.md has no pip install of {distribution}')
            continue
        expected = module if key is ROS_PACKAGE else key
        if expected not in run_depends:
            problems.append(f'{module}: no exec_depend {expected}')
    assert not problems, problems


def test_launch_and_test_imports_are_declared(package: Package,
                                              setup_arguments: dict[str, Any]) -> None:
    """Declare what launch/*.launch.py imports (exec) and what test/ imports (test)."""
    launch_imports = set(_third_party_imports(REPO_ROOT / 'launch')) - set(PYTHON_DEPENDENCIES)
    assert launch_imports == LAUNCH_DEPENDENCIES
    assert LAUNCH_DEPENDENCIES <= _run_depends(package)
    test_imports = _third_party_imports(REPO_ROOT / 'test')
    unclassified = sorted(set(test_imports) - set(PYTHON_DEPENDENCIES) - set(TEST_DEPENDENCIES))
    assert not unclassified, f'classify these test imports in TEST_DEPENDENCIES: {unclassified}'
    declared = {dependency.name for dependency in
                package.exec_depends + package.test_depends + package.build_depends}
    installed = (_requirement_names(setup_arguments['extras_require']['test'])
                 | _requirement_names(setup_arguments['install_requires']))
    for module in set(test_imports) & set(TEST_DEPENDENCIES):
        key, distribution = TEST_DEPENDENCIES[module]
        assert key in declared, f'{module} (test/): no test_depend {key}'
        assert _normalised(distribution) in installed, f'{module}: {distribution} not in test'


# --- `esd` on PATH in a colcon install -----------------------------------------------------------

LAUNCHER = REPO_ROOT / 'scripts' / 'esd'


def test_setup_installs_the_esd_launcher_to_bin(setup_arguments: dict[str, Any]) -> None:
    """Ship scripts/esd as the data file bin/esd (colcon puts <prefix>/bin on PATH)."""
    data_files = dict(setup_arguments['data_files'])
    assert data_files['bin'] == ['scripts/esd']
    assert LAUNCHER.is_file() and os.access(LAUNCHER, os.X_OK)
    console_scripts = setup_arguments['entry_points']['console_scripts']
    assert 'esd = esd_ros.cli:main' in console_scripts   # what the launcher runs


def _prefix_with_launcher(root: Path) -> Path:
    (root / 'bin').mkdir(parents=True)
    shutil.copy2(LAUNCHER, root / 'bin' / 'esd')
    return root / 'bin' / 'esd'


def test_launcher_runs_the_console_script_in_lib_esd_ros(tmp_path: Path) -> None:
    """Run <prefix>/lib/esd_ros/esd, as a colcon install lays it out, with the arguments."""
    launcher = _prefix_with_launcher(tmp_path)
    console_script = tmp_path / 'lib' / 'esd_ros' / 'esd'
    console_script.parent.mkdir(parents=True)
    # The console script colcon installs starts the interpreter it was built with; here the one
    # running the tests, and it reports where it ran and what it got.
    console_script.write_text(f'#!{sys.executable}\nimport sys\nfrom esd_ros.cli import main\n'
                              'print("ran", sys.argv[0])\nsys.exit(main())\n')
    console_script.chmod(0o755)
    result = subprocess.run([str(launcher), '--help'], capture_output=True, text=True,
                            timeout=60, check=False)
    assert result.returncode == 0, result.stderr
    assert f'ran {console_script}\n' in result.stdout
    assert result.stdout.splitlines()[1].startswith('usage: esd ')


def test_launcher_outside_a_colcon_layout_runs_the_cli_module(tmp_path: Path) -> None:
    """Without lib/esd_ros/esd, run `python3 -m esd_ros.cli` with the interpreter beside it."""
    launcher = _prefix_with_launcher(tmp_path)
    (tmp_path / 'bin' / 'python3').symlink_to(sys.executable)
    result = subprocess.run([str(launcher), '--help'], capture_output=True, text=True,
                            timeout=60, check=False)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith('usage: esd ')
