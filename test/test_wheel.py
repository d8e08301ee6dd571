"""
The `ros2 run` layout, built for real: the wheel pip builds, and a colcon workspace install.

Both build from a copy of the package sources in a temporary directory (never in the work tree,
which other test sessions may be reading) and offline: the wheel without build isolation (the
test extras bring `wheel`), colcon with the interpreter running the tests.
"""

from __future__ import annotations

from importlib import metadata
import os
from pathlib import Path
import shutil
import subprocess
import sys
import zipfile

from conftest import REPO_ROOT
import pytest

from esd_ros.launch.launcher import START_ORDER

PACKAGE = 'esd_ros'
VERSION = metadata.version(PACKAGE)
SOURCES = ('setup.py', 'setup.cfg', 'package.xml', 'resource', 'config', 'launch', 'urdf',
           'scripts', PACKAGE)
BUILD_TIMEOUT_S = 180.0
SHARE_FILES = (
    'package.xml',
    'config/params.yaml',
    'config/scenarios/scenario1.yaml',
    'config/scenarios/scenario2.yaml',
    'config/scenarios/scenario3.yaml',
    'config/scenarios/scenario4.yaml',
    'launch/esd.launch.py',
    'urdf/esd_endoscope.urdf',
)
AMENT_MARKER = f'share/ament_index/resource_index/packages/{PACKAGE}'
EXECUTABLE_BITS = 0o111


def _copy_sources(destination: Path) -> Path:
    ignore = shutil.ignore_patterns('__pycache__', '*.pyc', '*.egg-info')
    destination.mkdir(parents=True)
    for name in SOURCES:
        source = REPO_ROOT / name
        if source.is_dir():
            shutil.copytree(source, destination / name, ignore=ignore)
        else:
            shutil.copy2(source, destination / name)
    return destination


def _run(command: list[str], cwd: Path, **kwargs: object) -> subprocess.CompletedProcess:
    result = subprocess.run(command, cwd=cwd, capture_output=True, text=True,
                            timeout=BUILD_TIMEOUT_S, check=False, **kwargs)
    assert result.returncode == 0, f'{command} failed:\n{result.stdout}\n{result.stderr}'
    return result


@pytest.fixture(scope='module')
def wheel(tmp_path_factory: pytest.TempPathFactory) -> zipfile.ZipFile:
    """Build the wheel once for this module's tests."""
    root = tmp_path_factory.mktemp('wheel')
    source = _copy_sources(root / 'src')
    _run([sys.executable, '-m', 'pip', 'wheel', '--no-deps', '--no-build-isolation',
          '--no-index', '--quiet', '-w', str(root / 'dist'), str(source)], cwd=root)
    (built,) = (root / 'dist').glob(f'{PACKAGE}-{VERSION}-*.whl')
    with zipfile.ZipFile(built) as archive:
        yield archive


def test_wheel_ships_the_ament_index_marker_package_xml_and_data(wheel: zipfile.ZipFile) -> None:
    """Put the ament index marker, package.xml, config, launch and urdf under share/."""
    names = set(wheel.namelist())
    data = f'{PACKAGE}-{VERSION}.data/data'
    assert f'{data}/{AMENT_MARKER}' in names
    missing = [path for path in SHARE_FILES if f'{data}/share/{PACKAGE}/{path}' not in names]
    assert not missing, f'the wheel lacks share/{PACKAGE}/ {missing}'
    assert f'{PACKAGE}/launch/launcher.py' in names
    assert all(f'{PACKAGE}/ros/nodes/{name}.py' in names for name in START_ORDER)
    assert not any(name.startswith('test/') for name in names)
    # bin/esd, the launcher a colcon install puts on PATH, keeps its executable bit
    launcher = wheel.getinfo(f'{data}/bin/esd')
    assert (launcher.external_attr >> 16) & EXECUTABLE_BITS == EXECUTABLE_BITS


def test_wheel_declares_an_entry_point_per_node(wheel: zipfile.ZipFile) -> None:
    """Declare one console script per node executable (plus esd), each a node's main()."""
    text = wheel.read(f'{PACKAGE}-{VERSION}.dist-info/entry_points.txt').decode()
    scripts = {}
    section = None
    for line in text.splitlines():
        line = line.strip()
        if line.startswith('['):
            section = line.strip('[]')
        elif '=' in line and section == 'console_scripts':
            name, target = (part.strip() for part in line.split('=', 1))
            scripts[name] = target
    assert set(scripts) == set(START_ORDER) | {'esd'}
    for name in START_ORDER:
        assert scripts[name] == f'{PACKAGE}.ros.nodes.{name}:main'


def test_colcon_build_installs_the_executables_where_ros2_run_looks(tmp_path: Path) -> None:
    """Build a workspace with colcon: install/esd_ros/lib/esd_ros/<node> runs from there."""
    colcon = shutil.which('colcon', path=str(Path(sys.executable).parent)) or shutil.which(
        'colcon')
    assert colcon, 'colcon not installed: pip install -e .[test] brings colcon-core/-ros'
    _copy_sources(tmp_path / 'src' / PACKAGE)
    environment = dict(os.environ, COLCON_HOME=str(tmp_path / 'colcon_home'))
    environment.pop('AMENT_PREFIX_PATH', None)
    _run([colcon, 'build', '--base-paths', 'src', '--build-base', 'build',
          '--install-base', 'install', '--event-handlers', 'console_direct-'],
         cwd=tmp_path, env=environment)
    prefix = tmp_path / 'install' / PACKAGE
    for name in START_ORDER:
        executable = prefix / 'lib' / PACKAGE / name
        assert executable.is_file() and os.access(executable, os.X_OK), executable
    assert (prefix / AMENT_MARKER).is_file()
    share = prefix / 'share' / PACKAGE
    missing = [path for path in SHARE_FILES if not (share / path).is_file()]
    assert not missing, f'{share} lacks {missing}'
    # Run one installed executable as `ros2 run` would (the prefix on AMENT_PREFIX_PATH): it
    # imports the installed package and finds the bundled scenarios in the installed share/.
    (site_packages,) = (prefix / 'lib').glob('python3*/site-packages')
    environment = dict(os.environ, AMENT_PREFIX_PATH=str(prefix),
                       PYTHONPATH=str(site_packages))
    environment.pop('ESD_ROS_SHARE', None)
    # Every module the executables need comes from the install, not from this work tree (an
    # editable install of it would otherwise fill in what the install lacks).
    modules = ([f'{PACKAGE}.ros.nodes.{name}' for name in START_ORDER]
               + [f'{PACKAGE}.launch.launcher'])
    located = _run([sys.executable, '-c', 'import importlib, sys\n'
                    'for name in sys.argv[1:]:\n'
                    '    print(importlib.import_module(name).__file__)', *modules],
                   cwd=tmp_path, env=environment).stdout.split()
    outside = [path for path in located if not Path(path).is_relative_to(site_packages)]
    assert not outside, f'not installed by colcon (found elsewhere): {outside}'
    result = subprocess.run(
        [str(prefix / 'lib' / PACKAGE / 'planner'), '--ros-args', '-p',
         'scenario:=no_such_scenario'],
        cwd=tmp_path, env=environment, capture_output=True, text=True,
        timeout=BUILD_TIMEOUT_S, check=False,
    )
    assert result.returncode == 2, result.stdout + result.stderr
    assert str(share / 'config' / 'scenarios' / 'no_such_scenario.yaml') in result.stderr
    assert 'scenario1' in result.stderr
    # The documented way in: `. install/setup.bash` (colcon-bash) puts install/esd_ros/bin first
    # on PATH, and the `esd` there runs the installed package.
    launcher = prefix / 'bin' / 'esd'
    assert launcher.is_file() and os.access(launcher, os.X_OK), launcher
    environment = dict(os.environ)
    for name in ('AMENT_PREFIX_PATH', 'PYTHONPATH', 'ESD_ROS_SHARE'):
        environment.pop(name, None)
    shell = _run(['bash', '-c', '. install/setup.bash && command -v esd && esd --help && '
                  'echo "AMENT_PREFIX_PATH=$AMENT_PREFIX_PATH"'], cwd=tmp_path, env=environment)
    lines = shell.stdout.splitlines()
    assert lines[0] == str(launcher)
    assert lines[1].startswith('usage: esd ')
    assert f'AMENT_PREFIX_PATH={prefix}' in lines
