"""The generator's hot path compiled: ``fieldbus.c``, built on first use against the installed MuJoCo.

With it an episode runs whole in one call (``CompiledCycles.episode``), block by block: the
1 kHz cycles — measurement, controller with the feed-forward's model terms, bus, ``mj_step``,
logging — then the block's schema channels, checks and running statistics (``CompiledPost``),
then each channel's CRC-32 and ``pwrite`` (``sink``) while the block is still in cache. The
numpy loop on ``mujoco.batch`` and numpy's post-processing (``numpy_loop.py``, ``post.py``) are its reference:
the same channels bit for bit, the statistics to rounding (``tests/sim/test_fieldbus.py``).

It is compiled once per MuJoCo version and source with the system's C compiler (``cc``, or
``$CC``) into ``$XDG_CACHE_HOME/hybridmech`` (``~/.cache/hybridmech``) and linked against the
``libmujoco`` that the ``mujoco`` package ships, so its struct layouts are always the running
MuJoCo's. Without a compiler the generator keeps the numpy loop (~40 % slower end to end);
``HYBRIDMECH_LOOP=numpy`` asks for it.

The structs it shares with this binding live in ``fieldbus.h``; their ctypes mirrors (``mirrors.py``) are
checked against the layout the build exports (``hm_layout()``) when it loads, and a library
whose structs differ is refused in one line that names the field (``layout_mismatch``).
"""

from __future__ import annotations

import contextlib
import copy
import ctypes
import functools
import hashlib
import os
import shlex
import subprocess
import tempfile
from pathlib import Path

import mujoco
import numpy as np

from hybridmech.sim.native.mirrors import ERROR_SIZE, Chunk, Column, Outcome, Post, Sink, Stat

_p = ctypes.c_void_p

SOURCE = Path(__file__).with_name("fieldbus.c")
HEADER = SOURCE.with_name("fieldbus.h")  # the structs mirrored below; fieldbus.c includes it
BINDING = "hybridmech/sim/native/mirrors.py"  # where a refusal sends the reader
# -O3 vectorizes the statistics across columns; with no fast-math and no contraction the bits are -O2's
FLAGS = ["-O3", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math"]
def _mujoco_library() -> Path:
    here = Path(mujoco.__file__).parent
    found = sorted(here.glob("libmujoco.so*")) or sorted(here.glob("libmujoco*.dylib"))
    if not found:
        raise OSError(f"no libmujoco shared library in {here}")
    return found[0]


@contextlib.contextmanager
def profiler_off():
    """MuJoCo's built-in profiler off for the duration; the timer set before is put back after.

    The profiler runs whenever ``mjcb_time`` is set, and MuJoCo's Python bindings set it when they
    load (``mujoco.get_mjcb_time()`` still answers None, and ``set_mjcb_time(None)`` puts the
    bindings' timer back). Every stage of every ``mj_step`` then reads the clock for the statistics
    in ``mjData.timer``: 10–15 % of a step of these mechanisms here. The generator reads no timers,
    so its loops run as MuJoCo's C library does by default, without one. Like every MuJoCo
    callback the timer is process-wide: this is not for threads that step MuJoCo side by side.
    """
    slot = _timer_slot()
    if slot is None:  # no libmujoco beside the bindings: leave the profiler as it is
        yield
        return
    previous, slot.value = slot.value, None
    try:
        yield
    finally:
        slot.value = previous


@functools.cache
def _timer_slot() -> ctypes.c_void_p | None:
    """MuJoCo's ``mjcb_time`` global, as a settable pointer; None where libmujoco is not found."""
    try:
        return ctypes.c_void_p.in_dll(ctypes.CDLL(str(_mujoco_library())), "mjcb_time")
    except (OSError, ValueError):
        return None


def _cache_dir() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "hybridmech"


def library() -> ctypes.CDLL | None:
    """The compiled loop, built if this MuJoCo and source have not been built before; None when it
    cannot be (no compiler, ``HYBRIDMECH_LOOP=numpy``, or its structs are not the mirrors here):
    see ``unavailable()``."""
    return _load()[0]


def unavailable() -> str:
    """Why ``library()`` is None ("" when it is not)."""
    return _load()[1]


@functools.cache
def _load(extra_flags: tuple[str, ...] = ()) -> tuple[ctypes.CDLL | None, str]:
    """The compiled loop and "", or None and why not. ``extra_flags``: more compiler flags, for a
    test build (they are part of the cache key, so the variant is a library of its own)."""
    if os.environ.get("HYBRIDMECH_LOOP", "").lower() == "numpy":
        return None, "HYBRIDMECH_LOOP=numpy"
    try:
        built, why = _build([*FLAGS, *extra_flags])
        if built is None:
            return None, why
        cdll = ctypes.CDLL(str(built))
    except (OSError, subprocess.SubprocessError) as exc:  # no compiler, no cache folder, no libmujoco
        return None, str(exc)
    mismatch = layout_mismatch(cdll)
    if mismatch:  # its structs are not the mirrors': calling in would read and write the wrong bytes
        return None, mismatch
    cdll.hm_run.restype = None
    cdll.hm_run.argtypes = [ctypes.POINTER(Chunk), ctypes.c_int, ctypes.c_int, ctypes.c_int, _p, _p, _p]
    cdll.hm_write.restype = ctypes.c_int
    ll = ctypes.c_longlong
    cdll.hm_write.argtypes = [ctypes.POINTER(Sink), ctypes.c_int, _p, _p, ll, ll, _p]
    cdll.hm_episode.restype = None
    cdll.hm_episode.argtypes = [ctypes.POINTER(Chunk), ctypes.POINTER(Post), ctypes.POINTER(Sink), ctypes.c_int, ll, _p, ctypes.POINTER(Outcome)]
    cdll.hm_any_nonfinite.restype = ctypes.c_int
    cdll.hm_any_nonfinite.argtypes = [_p, ctypes.c_size_t]
    for name in ("hm_sin", "hm_cos"):
        getattr(cdll, name).restype, getattr(cdll, name).argtypes = None, [_p, _p, ctypes.c_size_t]
    cdll.hm_pow.restype, cdll.hm_pow.argtypes = None, [_p, ctypes.c_double, _p, ctypes.c_size_t]
    return cdll, ""


def _build(flags: list[str]) -> tuple[Path | None, str]:
    """fieldbus.c compiled with ``flags``, from the cache where this MuJoCo, compiler, flags,
    source and header have been built before; None and why where it cannot be."""
    lib = _mujoco_library()
    compiler = shlex.split(os.environ.get("CC") or "cc")
    sources = b"".join(hashlib.sha256(path.read_bytes()).digest() for path in (SOURCE, HEADER))
    key = hashlib.sha256(sources + f"{mujoco.__version__} {lib} {compiler} {flags}".encode()).hexdigest()[:16]
    built = _cache_dir() / f"fieldbus-{key}.so"
    if built.exists():
        return built, ""
    built.parent.mkdir(parents=True, exist_ok=True)
    include = Path(mujoco.__file__).parent / "include"
    with tempfile.TemporaryDirectory(dir=built.parent) as tmp:  # then renamed: concurrent builds never see half a file
        partial = Path(tmp) / built.name
        command = [
            *compiler,
            *flags,
            f"-I{include}",
            f"-I{HEADER.parent}",
            str(SOURCE),
            "-o",
            str(partial),
            f"-L{lib.parent}",
            f"-l:{lib.name}",
            f"-Wl,-rpath,{lib.parent}",
            "-lm",
        ]
        try:
            done = subprocess.run(command, capture_output=True, text=True)
        except FileNotFoundError:
            return None, f"no C compiler: {compiler[0]} not found"
        if done.returncode:
            return None, f"{compiler[0]} failed: {(done.stderr.strip().splitlines() or ['?'])[0]}"
        os.replace(partial, built)
    return built, ""


class _LayoutRow(ctypes.Structure):
    """fieldbus.h's HmLayout: a struct's own row (``field`` NULL, ``size`` its sizeof), then one
    row per field in declaration order; bytes."""

    _fields_ = [("type", ctypes.c_char_p), ("field", ctypes.c_char_p), ("offset", ctypes.c_longlong), ("size", ctypes.c_longlong)]


MIRRORS = {mirror.__name__: mirror for mirror in (Chunk, Stat, Post, Column, Sink, Outcome)}


def layout_mismatch(cdll: ctypes.CDLL) -> str:
    """Empty where the structs ``cdll`` was compiled with (its ``hm_layout()`` table) are the
    ctypes mirrors above, byte for byte; else one line naming the first struct and field that
    differ: a field on one side only, its offset or size, the struct's sizeof. The same names at
    the same offsets are the same order (offsets grow with declaration order on both sides)."""
    stale = f"{BINDING}'s mirror is out of date"
    try:
        table = cdll.hm_layout
    except AttributeError:
        return f"the compiled fieldbus.c exports no hm_layout(), so its structs cannot be checked against {BINDING}'s mirrors"
    table.restype, table.argtypes = ctypes.POINTER(_LayoutRow), [ctypes.POINTER(ctypes.c_int)]
    count = ctypes.c_int()
    rows = table(ctypes.byref(count))[: count.value]
    sizes: dict[str, int] = {}
    fields: dict[str, dict[str, tuple[int, int]]] = {}  # struct: {field: (offset, size)}, in order
    for row in rows:
        struct = row.type.decode()
        if row.field is None:
            sizes[struct], fields[struct] = row.size, {}
        else:
            fields[struct][row.field.decode()] = row.offset, row.size
    unknown = [struct for struct in MIRRORS if struct not in sizes]
    if unknown:
        return f"the binding's {unknown[0]} is not among fieldbus.h's structs: {stale}"
    for struct, c_fields in fields.items():
        mirror = MIRRORS.get(struct)
        if mirror is None:
            return f"fieldbus.h's {struct} has no mirror in the binding: {stale}"
        ours = {name: (getattr(mirror, name).offset, getattr(mirror, name).size) for name, *_ in mirror._fields_}
        for name, (offset, size) in c_fields.items():
            where = f"fieldbus.h's {struct}.{name}"
            if name not in ours:
                return f"{where} ({size} bytes at byte {offset}) is not in the binding's {struct}: {stale}"
            if ours[name][0] != offset:
                return f"{where} is at byte {offset}, the binding's at {ours[name][0]}: {stale}"
            if ours[name][1] != size:
                return f"{where} is {size} bytes, the binding's {ours[name][1]}: {stale}"
        extra = [name for name in ours if name not in c_fields]
        if extra:
            return f"the binding's {struct}.{extra[0]} is not in fieldbus.h's {struct}: {stale}"
        if ctypes.sizeof(mirror) != sizes[struct]:
            return f"fieldbus.h's {struct} is {sizes[struct]} bytes, the binding's {ctypes.sizeof(mirror)}: {stale}"
    return ""


# the fields the feed-forward reads from the latest sample, as Batch.bind gives them: (n, ...)
SAMPLED = ("site_xpos", "xpos", "xmat", "xaxis", "xanchor", "qfrc_bias", "qfrc_passive", "M")
_SAMPLE_SLOTS = dict(zip(SAMPLED, ("s_site_xpos", "s_xpos", "s_xmat", "s_xaxis", "s_xanchor", "s_bias", "s_passive", "s_M"), strict=True))
_LOG_SLOTS = {
    "time": "time", "q_exact": "q", "qd_exact": "qd", "ctrl_cmd": "cmd", "ctrl_applied": "applied_log", "qacc": "qacc",
    "qfrc_bias": "bias", "qfrc_passive": "passive", "qfrc_constraint": "constraint", "qfrc_actuator": "actuation",
    "M": "M", "site_xpos": "site_xpos", "xanchor": "xanchor", "ee_xmat": "ee_xmat",
    "q_ref": "ref_log", "qd_ref": "dref_log", "qdd_ref": "ddref_log",
}  # fmt: skip


def _pinned(a: np.ndarray, *, keep: list) -> int:
    """The address of ``a`` for fieldbus.c, which reads it C-contiguous; ``keep`` holds it alive."""
    assert a.flags.c_contiguous, "fieldbus.c reads C-contiguous arrays"
    keep.append(a)
    return a.ctypes.data


class CompiledCycles:
    """One chunk's episodes, stepped by ``fieldbus.c``.

    ``inp`` is the chunk's ``sim.inputs.ChunkInput`` (not imported here: inputs → control → libm
    → this module would be a cycle); ``arrays`` holds the loop's inputs and state by Chunk field
    name (all float64, C-contiguous, kept alive here), ``logs`` the block logs by schema name,
    (n, B, ...) each.
    """

    def __init__(self, inp, *, arrays: dict[str, np.ndarray], logs: dict[str, np.ndarray]):
        self.lib = library()
        models, home = [mech.model for mech in inp.mechs], inp.home
        n, m = len(models), models[0]
        # a model and an mjData per configuration, private: the loop sets the model's timestep
        # before every step, and keeps each episode's state in a row of its own (as
        # mujoco.batch does: one mjData stays in cache)
        private: dict[int, tuple[mujoco.MjModel, mujoco.MjData]] = {}
        for model in models:
            if id(model) not in private:
                own = copy.copy(model)
                private[id(model)] = own, mujoco.MjData(own)
        self.models = [private[id(model)][0] for model in models]
        self.datas = [private[id(model)][1] for model in models]
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        self.states = np.zeros((n, mujoco.mj_stateSize(m, spec)))
        self.sample = {name: np.zeros((n,) + getattr(self.datas[0], name).shape) for name in SAMPLED}
        for i, (model, data) in enumerate(zip(self.models, self.datas, strict=True)):
            mujoco.mj_resetData(model, data)
            data.qpos[:] = home[i]
            mujoco.mj_forward(model, data)
            mujoco.mj_getState(model, data, self.states[i], spec)
            for name in SAMPLED:
                self.sample[name][i] = getattr(data, name)
        self._keep = [self.models, self.datas]
        self.status = np.zeros(n, np.uint8)
        self.cycle = np.zeros(n, np.int32)
        self.errors = np.zeros((n, ERROR_SIZE), np.uint8)
        pointer = functools.partial(_pinned, keep=self._keep)

        ints = [np.ascontiguousarray(x, np.int32) for x in (inp.act, inp.actuator)]
        addresses = [(_p * n)(*(x._address for x in self.models)), (_p * n)(*(x._address for x in self.datas))]
        self._keep += ints + addresses
        c = Chunk(
            n=n, na=inp.na, nv=m.nv, nM=m.nC, nsite=m.nsite, nbody=m.nbody, njnt=m.njnt, ee=inp.ee,
            window=inp.window, latency=inp.latency, substeps=inp.substeps, block=next(iter(logs.values())).shape[1], max_speed=inp.max_speed,
            cycles=inp.cycles, check_cycles=inp.check_cycles, forward_at_sample=int(inp.forward_at_sample), feedforward=int(inp.feedforward), period=inp.period,
            npassive=len(arrays["passive_dofs"]),
            nend=len(arrays["end_site"]),
            nstate=self.states.shape[1], models=addresses[0], datas=addresses[1], states=pointer(self.states),
            act=ints[0].ctypes.data_as(ctypes.POINTER(ctypes.c_int)), actuator=ints[1].ctypes.data_as(ctypes.POINTER(ctypes.c_int)),
        )  # fmt: skip
        for name, a in arrays.items():
            setattr(c, name, pointer(a))
        c.cycle = pointer(self.cycle)
        for name, a in logs.items():
            setattr(c, _LOG_SLOTS[name], pointer(a))
        for name, a in self.sample.items():
            setattr(c, _SAMPLE_SLOTS[name], pointer(a))
        if inp.controller is not None:  # the feed-forward on the nominal model, at each episode's samples
            self.ff_model = copy.copy(inp.controller.model)
            self.ff_data = mujoco.MjData(self.ff_model)
            self.ff_state = np.concatenate([home, np.zeros_like(home)], axis=1)  # the first sample: at rest at home
            c.ff_model, c.ff_data, c.ff_state = self.ff_model._address, self.ff_data._address, pointer(self.ff_state)
            self._keep += [self.ff_model, self.ff_data]
        self.chunk = ctypes.byref(c)

    def run(self, k0: int, k1: int, b0: int, alive: np.ndarray) -> dict[int, tuple[int, str | None]]:
        """Cycles [k0, k1) of the live episodes (``alive``) of the block that starts at b0; the
        episodes that failed: {episode: (cycle, MuJoCo's error, or None where the state
        diverged)}. The feed-forward's model terms are refreshed every ``period`` cycles and the
        state is checked after every ``check_cycles``, as the numpy loop does."""
        alive_bytes = np.ascontiguousarray(alive, np.uint8)
        self.status[:] = 0
        self.lib.hm_run(self.chunk, k0, k1, b0, alive_bytes.ctypes.data, self.status.ctypes.data, self.errors.ctypes.data)
        return self._failed()

    def episode(self, i: int, post: CompiledPost, out: Sink, slot: int, crcs: np.ndarray) -> Outcome:
        """All cycles of episode i, block by block, each block's channels, statistics and checks
        (``post``) and its write (``out``, into file row ``slot``, CRC-32s onto ``crcs``
        (columns,) uint32) while it is in cache; it stops at the first failure."""
        outcome = Outcome()
        assert crcs.dtype == np.uint32 and crcs.flags.c_contiguous
        self.lib.hm_episode(self.chunk, post.post, ctypes.byref(out), i, slot, crcs.ctypes.data, ctypes.byref(outcome))
        return outcome

    def _failed(self):
        return {
            int(i): (int(self.cycle[i]), bytes(self.errors[i]).split(b"\0", 1)[0].decode(errors="replace") if self.status[i] == 2 else None)
            for i in np.flatnonzero(self.status)
        }


class CompiledPost:
    """A chunk's block post-processing by ``fieldbus.c``, for ``CompiledCycles.episode``:
    ``post.BlockPost``'s channels, checks and running statistics.

    ``sizes`` and ``arrays`` fill Post's fields by name (arrays C-contiguous, kept alive here);
    ``checks`` are the (n, B, ...) float channels checked for non-finite values, in schema
    order; ``stats`` pairs each channel's (n, B, ...) source with its running (mean, m2, min,
    max) arrays, (n, ...) each.
    """

    def __init__(self, sizes: dict[str, int | float], arrays: dict[str, np.ndarray], checks: list[np.ndarray], stats: list[tuple[np.ndarray, tuple]]):
        self.lib = library()
        self._keep: list = []
        pointer = functools.partial(_pinned, keep=self._keep)

        p = Post(**sizes)
        for name, a in arrays.items():
            setattr(p, name, pointer(a))
        check_ptrs = (_p * max(len(checks), 1))(*(pointer(a) for a in checks))
        widths = (ctypes.c_int * max(len(checks), 1))(*(int(np.prod(a.shape[2:], dtype=int)) for a in checks))
        table = (Stat * max(len(stats), 1))(
            *(Stat(pointer(src), int(np.prod(src.shape[2:], dtype=int)), *(pointer(x) for x in out)) for src, out in stats)
        )
        p.ncheck, p.check, p.check_width, p.nstat, p.stats = len(checks), check_ptrs, widths, len(stats), table
        self._keep += [check_ptrs, widths, table, p]
        self.post = ctypes.byref(p)


@functools.cache
def crc32_functions() -> tuple[tuple[int, int], ...]:
    """The CRC-32s at hand for fieldbus.c, best first, as (address, kind): libdeflate's (kind 1)
    where the system has it, ~5x zlib's speed here; zlib's crc32 (0), the one Python's
    zlib.crc32 calls. The same checksum either way."""
    import ctypes.util

    found = []
    for kind, library, symbol in ((1, "deflate", "libdeflate_crc32"), (0, "z", "crc32")):
        name = ctypes.util.find_library(library)
        try:
            found.append((ctypes.cast(getattr(ctypes.CDLL(name), symbol), _p).value, kind))
        except (OSError, AttributeError, TypeError):  # not found (name None), or no such symbol
            continue
    return tuple(found)


def sink(fd: int, columns: list[tuple[np.ndarray, int]], frames_per_episode: int, *, crc32: tuple[int, int] | None = None) -> Sink | None:
    """fieldbus.c's writer of ``columns`` into file ``fd``, each an (r, B, ...) array (each row's
    frames contiguous, of the file's dtype) with the file offset of its frame 0 — or, where fd
    is -1, the address of a (rows, K, ...) array in memory; None where the C code or a CRC-32 is
    not at hand. ``crc32``: one of ``crc32_functions()`` (the first by default)."""
    lib, crc32 = library(), crc32 or next(iter(crc32_functions()), None)
    if lib is None or crc32 is None:
        return None
    cols = (Column * len(columns))()
    for col, (a, offset) in zip(cols, columns, strict=True):
        assert a[0].flags.c_contiguous, "each row's frames in one piece"
        col.base, col.episode_stride, col.frame_bytes, col.offset = a.ctypes.data, a.strides[0], a[0, :1].nbytes, offset
    out = Sink(fd=fd, crc32=crc32[0], crc32_kind=crc32[1], ncol=len(columns), cols=cols, frames_per_episode=frames_per_episode)
    out.keep = (cols, columns)  # the arrays it points into
    return out


def write_block(out: Sink, rows: np.ndarray, slots: np.ndarray, start: int, frames: int, crcs: np.ndarray) -> None:
    """Frames [start, start + frames) of the sink's rows 0 … r-1 into file rows ``slots`` (r),
    each CRC-32'd onto ``crcs`` (n, columns) uint32 row ``rows[e]``: ``data.RawWriter.block``."""
    assert crcs.dtype == np.uint32 and crcs.flags.c_contiguous and crcs.shape[1] == out.ncol
    pos, slot = np.ascontiguousarray(rows, np.int64), np.ascontiguousarray(slots, np.int64)
    err = library().hm_write(ctypes.byref(out), len(pos), pos.ctypes.data, slot.ctypes.data, start, frames, crcs.ctypes.data)
    if err:
        raise OSError(err, os.strerror(err))
