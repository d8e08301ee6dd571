"""Code style as ament_lint would check it (flake8 + pep257 rules, 99 columns), via ruff."""

from __future__ import annotations

import subprocess
import sys

from conftest import REPO_ROOT


def test_ruff_is_clean() -> None:
    """Pass ruff with the repository's ament-style configuration (ruff.toml)."""
    result = subprocess.run(
        [sys.executable, '-m', 'ruff', 'check', '--config', str(REPO_ROOT / 'ruff.toml'),
         str(REPO_ROOT)],
        capture_output=True, text=True, check=False,
    )
    assert result.returncode == 0, result.stdout + result.stderr
