"""The layers: an import-linter contract, and the offline tools running without any ROS wheel."""

from __future__ import annotations

from pathlib import Path
import subprocess
import sys

from conftest import REPO_ROOT
import pytest

REFERENCE_BAG = REPO_ROOT / 'bags' / 'reference' / 'scenario1'
# What the ROS 2 wheels install (rclpy and the message packages the stack uses).
ROS_MODULES = ('rclpy', 'rosidl_parser', 'builtin_interfaces', 'diagnostic_msgs', 'geometry_msgs',
               'nav_msgs', 'rcl_interfaces', 'rosgraph_msgs', 'sensor_msgs', 'std_msgs',
               'visualization_msgs')
# Run esd with every ROS module unimportable, as in a venv without the ROS wheels.
WITHOUT_ROS = f'''
import importlib.abc, sys
class NoRos(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in {ROS_MODULES!r}:
            raise ModuleNotFoundError(f'No module named {{name!r}} (ROS wheels not installed)')
        return None
sys.meta_path.insert(0, NoRos())
from esd_ros.cli import main
sys.exit(main(sys.argv[1:]))
'''


def test_the_import_linter_contracts_are_kept() -> None:
    """Each layer imports only from below; core, contract, bags and analysis never touch ROS."""
    linter = Path(sys.executable).with_name('lint-imports')
    done = subprocess.run([str(linter), '--config', str(REPO_ROOT / '.importlinter')],
                          cwd=REPO_ROOT, capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stdout + done.stderr
    assert 'Contracts: 2 kept, 0 broken.' in done.stdout


def _esd_without_ros(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-c', WITHOUT_ROS, *args], cwd=cwd,
                          capture_output=True, text=True, check=False, timeout=300)


def test_the_guard_really_hides_rclpy(tmp_path: Path) -> None:
    """The subprocess below cannot import rclpy (else the next tests would prove nothing)."""
    done = _esd_without_ros('sim', 'scenario1', '--duration', '0.1', '--bag',
                            str(tmp_path / 'bag'), cwd=tmp_path)
    assert done.returncode != 0
    assert 'ROS wheels not installed' in done.stdout + done.stderr


@pytest.mark.parametrize('command', [
    ('verify', str(REFERENCE_BAG)),
    ('verify', str(REFERENCE_BAG), '--json'),
    ('plot', str(REFERENCE_BAG), '-o', 'figure.png'),
    ('robustness', 'scenario1', '--seeds', '2', '--duration', '1', '--jobs', '1'),
])
def test_offline_tools_run_without_ros(tmp_path: Path, command: tuple[str, ...]) -> None:
    """Run `esd verify`, `esd plot` and `esd robustness` with no ROS wheel importable."""
    done = _esd_without_ros(*command, cwd=tmp_path)
    output = done.stdout + done.stderr
    assert 'ROS wheels not installed' not in output, output
    assert 'Traceback' not in output, output
    if command[0] == 'plot':
        assert done.returncode == 0, output
        assert (tmp_path / 'figure.png').stat().st_size > 0
    elif command[0] == 'verify':
        assert done.returncode == 0, output
    else:
        assert done.returncode in (0, 1), output
