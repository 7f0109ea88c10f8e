"""The ``hybridmech`` CLI as users run it: a subprocess, and what a clean user error looks like."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def run_cli(*args, cwd=None, timeout=600, env=None):
    """Run ``python -m hybridmech ARGS`` in a subprocess; returns the CompletedProcess."""
    return subprocess.run([sys.executable, "-m", "hybridmech", *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=timeout, env=env)


def assert_one_line_error(proc, *words):
    """A user error: non-zero exit, one line on stderr naming the problem, no traceback."""
    assert proc.returncode != 0, proc.stdout
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    for word in words:
        assert word.lower() in lines[0].lower(), lines[0]
