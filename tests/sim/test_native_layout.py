"""The binding checks itself: fieldbus.h's structs against fieldbus.py's ctypes mirrors, at load.

Real builds with the system's compiler: the normal one loads and its exported layout is the
mirrors', field for field; a variant compiled with ``-DHM_LAYOUT_DRIFT_TEST`` (fieldbus.h grows a
field the binding does not know, in padding, so no offset or sizeof moves) is refused in one
line naming the struct and the field, and the generator falls back to the numpy loop saying so.
"""

import ctypes
import json
import os
import shlex
import shutil
import subprocess
import sys

import pytest

from hybridmech.sim.native import fieldbus

COMPILER = shlex.split(os.environ.get("CC") or "cc")
pytestmark = pytest.mark.skipif(shutil.which(COMPILER[0]) is None, reason=f"no C compiler: {COMPILER[0]} not found")

DRIFT = "-DHM_LAYOUT_DRIFT_TEST"
REFUSAL = (
    "fieldbus.h's Chunk.drift_test (4 bytes at byte 52) is not in the binding's Chunk: hybridmech/sim/native/mirrors.py's mirror is out of date"
)


@pytest.fixture
def bare_env(tmp_path, monkeypatch):
    """A cache of its own (every build here is fresh) and no ``HYBRIDMECH_LOOP`` override."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv("HYBRIDMECH_LOOP", raising=False)
    return tmp_path


@pytest.fixture(scope="module")
def normal_build(tmp_path_factory):
    """The normal build, fresh in a cache of its own, loaded past the process's cache: (lib, why)."""
    with pytest.MonkeyPatch.context() as env:
        env.setenv("XDG_CACHE_HOME", str(tmp_path_factory.mktemp("cache")))
        env.delenv("HYBRIDMECH_LOOP", raising=False)
        return fieldbus._load.__wrapped__()


def exported_layout(lib) -> list[tuple[str, str | None, int, int]]:
    """The build's ``hm_layout()`` table as (struct, field or None for its sizeof, offset, size)."""
    count = ctypes.c_int()
    rows = lib.hm_layout(ctypes.byref(count))[: count.value]
    return [(r.type.decode(), r.field and r.field.decode(), r.offset, r.size) for r in rows]


def test_the_build_loads_and_exports_the_mirrors_layout(normal_build):
    lib, why = normal_build
    assert lib is not None and why == ""
    assert fieldbus.layout_mismatch(lib) == ""
    # the table itself, row by row: every mirrored struct, its sizeof, every field in order
    expected = []
    for name, mirror in fieldbus.MIRRORS.items():
        expected.append((name, None, 0, ctypes.sizeof(mirror)))
        expected += [(name, field, getattr(mirror, field).offset, getattr(mirror, field).size) for field, *_ in mirror._fields_]
    assert exported_layout(lib) == expected


def test_a_drifted_header_is_refused_in_one_line_naming_the_field(bare_env):
    lib, why = fieldbus._load((DRIFT,))
    assert lib is None
    assert why == REFUSAL
    assert [p.name for p in (bare_env / "cache" / "hybridmech").iterdir()], "built, then refused (not a failed build)"


class OffsetDrift(ctypes.Structure):
    """Chunk's mirror with max_speed a float: it lands at byte 52, fieldbus.h's at 56."""

    _fields_ = [(name, ctypes.c_float if name == "max_speed" else kind) for name, kind in fieldbus.Chunk._fields_]


class SizeDrift(ctypes.Structure):
    """Outcome's mirror with a shorter error buffer, its last field: only the size moves."""

    _fields_ = [(name, ctypes.c_char * 100 if name == "error" else kind) for name, kind in fieldbus.Outcome._fields_]


class MissingInC(ctypes.Structure):
    """Sink's mirror with a field fieldbus.h's Sink does not have, at its end."""

    _fields_ = [*fieldbus.Sink._fields_, ("spare", ctypes.c_longlong)]


@pytest.mark.parametrize(
    ("struct", "mirror", "line"),
    [
        ("Chunk", OffsetDrift, "fieldbus.h's Chunk.max_speed is at byte 56, the binding's at 52"),
        ("Outcome", SizeDrift, "fieldbus.h's Outcome.error is 200 bytes, the binding's 100"),
        ("Sink", MissingInC, "the binding's Sink.spare is not in fieldbus.h's Sink"),
    ],
)
def test_a_drifted_mirror_is_refused_in_one_line_naming_the_field(normal_build, monkeypatch, struct, mirror, line):
    """The other side of the check: the real build against a mirror that drifted."""
    lib, why = normal_build
    assert lib is not None, why
    monkeypatch.setitem(fieldbus.MIRRORS, struct, mirror)
    assert fieldbus.layout_mismatch(lib) == f"{line}: hybridmech/sim/native/mirrors.py's mirror is out of date"


PROBE = """
import json
from hybridmech.gen.plan import configurations
from hybridmech.sim.chunk import simulate_chunk
from hybridmech.sim.episodes import tasks_for
from hybridmech.sim.native import fieldbus
from hybridmech.sim.scenario import load

sc = load().replace(episodes=1, duration_s=1.5, chunk_episodes=1)
try:
    simulate_chunk(configurations(6, None, sc), tasks_for(sc), sc, compiled=True)
    raised = None
except RuntimeError as exc:
    raised = str(exc)
print(json.dumps([fieldbus.library() is None, fieldbus.unavailable(), raised]))
"""


def test_the_refusal_reaches_the_library_the_chunk_and_gen(bare_env):
    """Built with the drift through ``$CC`` (the compiler's words are part of the cache key): the
    public face refuses it, and ``gen`` keeps the numpy loop and says why."""
    env = {**os.environ, "CC": shlex.join([*COMPILER, DRIFT])}
    done = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    refused, why, raised = json.loads(done.stdout)
    assert refused and why == REFUSAL
    assert raised == f"the compiled fieldbus loop is unavailable: {REFUSAL}"
    gen = [sys.executable, "-m", "hybridmech", "gen", "--dof", "6", "--episodes", "1", "--duration", "1.5"]
    done = subprocess.run([*gen, "--out", str(bare_env / "numpy.h5")], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert f"no compiled fieldbus loop ({REFUSAL})" in " ".join(done.stderr.split()), done.stderr
    assert "Traceback" not in done.stderr
