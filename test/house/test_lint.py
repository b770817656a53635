"""Linters as tests: ruff (style, imports, docstrings) and mypy (strict types)."""

from __future__ import annotations

from pathlib import Path
import subprocess
import sys

ROOT = Path(__file__).resolve().parents[2]


def test_ruff() -> None:
    out = subprocess.run([sys.executable, '-m', 'ruff', 'check', '--output-format', 'concise',
                          '.'], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_mypy() -> None:
    out = subprocess.run([sys.executable, '-m', 'mypy'], cwd=ROOT, capture_output=True,
                         text=True)
    assert out.returncode == 0, out.stdout + out.stderr
