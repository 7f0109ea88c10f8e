"""Shared pieces of the fault suite: tiny scenarios, a whole-file comparison, directory
snapshots, process-group reaping and an in-process CLI runner (its fixtures, the
uninterrupted reference runs, are in tests/faults/conftest.py).

Runs are kept small (a few 1–2 s episodes, a chunk per episode or two) so that the whole suite
fits in a few minutes on 2 cores; sizes live in ``SCENARIOS``.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
INJECT = ROOT / "tests" / "faults" / "_inject.py"  # run as a script: a signal at an exact point of gen

# kill: 8 chunks of one episode, long enough (≈1 s of simulation) to be hit mid-run
SCENARIOS = {
    "kill": {"episodes": 8, "duration_s": 1.5, "chunk_episodes": 1, "structure": {"configurations": 2}, "motion": {"ramp_s": 0.3}},
    "small": {"episodes": 4, "duration_s": 1.0, "chunk_episodes": 2, "structure": {"configurations": 2}, "motion": {"ramp_s": 0.3}},
}


def toml_text(table: dict) -> str:
    """A TOML document from a dict of scalars, lists and one level of tables."""

    def string(text: str) -> str:
        escaped = text.replace("\\", "\\\\").replace('"', '\\"')
        return '"' + "".join(f"\\u{ord(c):04x}" if ord(c) < 0x20 or ord(c) == 0x7F else c for c in escaped) + '"'

    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return string(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    top = [f"{json.dumps(k)} = {value(v)}" for k, v in table.items() if not isinstance(v, dict)]
    tables = [
        f"[{json.dumps(k)}]\n" + "".join(f"{json.dumps(kk)} = {value(vv)}\n" for kk, vv in v.items()) for k, v in table.items() if isinstance(v, dict)
    ]
    return "\n".join(top) + "\n" + "".join(tables)


def write_scenario(folder: Path, name: str = "small", extra: str = "") -> Path:
    """``SCENARIOS[name]`` with the tables of the TOML text ``extra`` merged in, as s.toml."""
    import tomllib

    table = json.loads(json.dumps(SCENARIOS[name]))
    for key, v in tomllib.loads(extra).items():
        table[key] = {**table.get(key, {}), **v} if isinstance(v, dict) else v
    path = folder / "s.toml"
    path.write_text(toml_text(table))
    return path


def gen_args(out: str = "data.h5", workers: int = 1, scenario: str = "s.toml") -> list[str]:
    """Relative paths: a run in another folder writes the same ``command`` attribute."""
    return ["gen", "--dof", "6", "--scenario", scenario, "--workers", str(workers), "--out", out]


def run(args, cwd: Path, timeout: float = 120, inject: tuple[str, str] | None = None) -> subprocess.CompletedProcess:
    """``hybridmech ARGS`` in a subprocess (optionally through the fault injector)."""
    head = [sys.executable, str(INJECT), *inject, "--"] if inject else [sys.executable, "-m", "hybridmech"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([*head, *map(str, args)], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)


def start(args, cwd: Path) -> subprocess.Popen:
    """``hybridmech ARGS`` in its own session (its process group id is its pid)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        [sys.executable, "-m", "hybridmech", *map(str, args)],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=True,
    )


def group_members(pgid: int) -> list[int]:
    """Live (non-zombie) processes of process group ``pgid``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rpartition(")")[2].split()
        except OSError:
            continue
        if fields[0] != "Z" and int(fields[2]) == pgid:
            found.append(int(entry.name))
    return found


def reap_group(pgid: int, wait_s: float = 5.0) -> list[int]:
    """Wait up to ``wait_s`` for the group to empty; returns (and then SIGKILLs, by pid) whatever
    is left, so a failing test leaves nothing running on the shared machine."""
    deadline = time.time() + wait_s
    while time.time() < deadline and group_members(pgid):
        time.sleep(0.1)
    left = group_members(pgid)
    for pid in left:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    return left


def contents(path: Path) -> dict:
    """Every dataset's value and every attribute of the file, keyed by HDF5 path.

    ``command`` (the command line, which names --workers) and ``checksums/meta`` (which covers
    it) are left out so runs with other --workers compare; ``open_dataset`` checks the latter."""
    out = {}
    with h5py.File(path, "r") as f:

        def visit(name, obj):
            for key, value in obj.attrs.items():
                if not (name == "" and key == "command"):
                    out[f"{name}@{key}"] = value
            if isinstance(obj, h5py.Dataset) and name != "checksums/meta":
                out[name] = obj[()]

        visit("", f)
        f.visititems(visit)
    return out


def assert_same_file(path: Path, reference: Path) -> None:
    from hybridmech.data import open_dataset

    with open_dataset(path) as ds:  # metadata checksum
        ds.check_data()  # data checksums
    a, b = contents(path), contents(reference)
    assert a.keys() == b.keys(), sorted(set(a) ^ set(b))
    for key in b:
        x, y = np.asarray(a[key]), np.asarray(b[key])
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), key


def snapshot(folder: Path) -> dict:
    """Every file under ``folder``: size, mtime and content hash."""
    out = {}
    for path in sorted(folder.rglob("*")):
        if path.is_file():
            st = path.stat()
            out[str(path.relative_to(folder))] = (st.st_size, st.st_mtime_ns, hashlib.sha256(path.read_bytes()).hexdigest())
        else:
            out[str(path.relative_to(folder))] = "dir"
    return out


def cli(*args) -> subprocess.CompletedProcess:
    """``hybridmech ARGS`` in this process (fast: no interpreter start, no imports). An exception
    other than SystemExit escaping ``main`` is a traceback a user would see: it propagates."""
    from hybridmech.cli import main

    out, err = io.StringIO(), io.StringIO()
    argv, code = sys.argv, 0
    sys.argv = ["hybridmech", *map(str, args)]
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            main()
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        sys.argv = argv
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())


def assert_clean_failure(proc, *words) -> str:
    """Non-zero exit, exactly one line on stderr naming ``words``, no traceback; returns it."""
    assert proc.returncode not in (0, None), proc.stdout[-2000:]
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert "Traceback" not in proc.stderr, proc.stderr
    assert len(lines) == 1, proc.stderr
    for word in words:
        assert word.lower() in lines[0].lower(), lines[0]
    return lines[0]


def _numbers(value):
    if isinstance(value, dict):
        value = list(value.values())
    if isinstance(value, list):
        for item in value:
            yield from _numbers(item)
    elif isinstance(value, float):
        yield value


def assert_no_nonfinite(path: Path) -> None:
    """No NaN or Inf anywhere in the file: float datasets (read in blocks), float attributes, and
    the numbers inside JSON attributes (``scenario``, ``diverged_episodes``, …)."""
    with h5py.File(path, "r") as f:

        def visit(name, obj):
            for key, value in obj.attrs.items():
                if isinstance(value, str):
                    with contextlib.suppress(json.JSONDecodeError):
                        assert all(np.isfinite(x) for x in _numbers(json.loads(value))), f"{name}@{key}"
                elif np.asarray(value).dtype.kind in "fc":
                    assert np.isfinite(value).all(), f"{name}@{key}"
            if isinstance(obj, h5py.Dataset) and obj.dtype.kind in "fc":
                if not obj.shape:
                    assert np.isfinite(obj[()]), name
                for start in range(0, obj.shape[0] if obj.shape else 0, 1 << 16):
                    assert np.isfinite(obj[start : start + (1 << 16)]).all(), name

        visit("", f)
        f.visititems(visit)


def journal_entries(path: Path) -> int:
    """Whole, parseable chunk lines of a journal (what a rerun will skip)."""
    if not path.exists():
        return 0
    count = 0
    for line in path.read_text().splitlines()[1:]:
        with contextlib.suppress(json.JSONDecodeError):
            json.loads(line)
            count += 1
    return count
