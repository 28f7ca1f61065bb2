"""The type check: mypy with the project's configuration (``[tool.mypy]`` in pyproject.toml:
core/, db/ and app/) finds nothing."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow  # about 30 s without mypy's cache (.mypy_cache), a second or two with it
def test_mypy_passes_with_the_project_configuration():
    pytest.importorskip("mypy")  # in the test extras, as are the stubs it needs
    proc = subprocess.run([sys.executable, "-m", "mypy"], cwd=ROOT, capture_output=True,
                          text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
