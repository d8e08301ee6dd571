"""README.md's two commands stay true: CI runs exactly the README's test command."""

from __future__ import annotations

import re

from conftest import REPO_ROOT


def _bash_blocks(text: str) -> list[str]:
    return [block.strip() for block in re.findall(r'```bash\n(.*?)```', text, flags=re.S)]


def test_ci_runs_the_readme_test_command() -> None:
    """Run in .ci/run, verbatim, the test command the README gives newcomers."""
    blocks = _bash_blocks((REPO_ROOT / 'README.md').read_text(encoding='utf-8'))
    setup, tests = blocks[0], blocks[1]
    assert 'pip install' in setup and setup.endswith('esd sim')
    ci_lines = (REPO_ROOT / '.ci' / 'run').read_text(encoding='utf-8').splitlines()
    assert tests in ci_lines
