"""Type checking and one error base: mypy over the package; every package error an EsdError."""

from __future__ import annotations

import importlib
import inspect
from pathlib import Path
import pkgutil
import subprocess
import sys

from conftest import REPO_ROOT

import esd_ros
from esd_ros.contract.errors import EsdError


def test_mypy_reports_no_errors_in_the_package(tmp_path: Path) -> None:
    """The package type-checks (mypy.ini: non-strict; untyped libraries are listed there)."""
    done = subprocess.run(
        [sys.executable, '-m', 'mypy', '--config-file', str(REPO_ROOT / 'mypy.ini'),
         '--cache-dir', str(tmp_path / 'mypy_cache')],
        cwd=REPO_ROOT, capture_output=True, text=True, check=False,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert 'Success: no issues found' in done.stdout


def _package_modules() -> list[str]:
    return [info.name for info in pkgutil.walk_packages(esd_ros.__path__, 'esd_ros.')]


def test_every_error_the_package_defines_is_an_esd_error() -> None:
    """One base: `except EsdError` catches every error esd_ros raises on purpose."""
    defined: list[type[BaseException]] = []
    for name in _package_modules():
        module = importlib.import_module(name)
        for _, value in inspect.getmembers(module, inspect.isclass):
            if issubclass(value, BaseException) and value.__module__ == name:
                defined.append(value)
    assert len(defined) >= 10, [error.__qualname__ for error in defined]
    strays = [f'{error.__module__}.{error.__qualname__}' for error in defined
              if not issubclass(error, EsdError)]
    assert not strays, f'not derived from EsdError: {strays}'


def test_package_errors_keep_their_builtin_base() -> None:
    """Code that catches ValueError or RuntimeError still catches what it did."""
    from esd_ros.bags.writer import BagPathError
    from esd_ros.core.scenario import ScenarioError
    from esd_ros.launch.launcher import LaunchError

    assert issubclass(ScenarioError, ValueError)
    assert issubclass(BagPathError, ValueError)
    assert issubclass(LaunchError, RuntimeError)
