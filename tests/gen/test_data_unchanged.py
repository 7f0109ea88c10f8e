"""Nothing changes in the data, on any machine: ``hybridmech gen --dof 8|10 --episodes 4
--duration 2 --seed 7`` writes the arrays whose digests are stored beside this file (a SHA-256 per
group: every /data channel, /episodes, /splits), with the compiled loop and with the numpy one,
and whatever the CPU: numpy's SIMD kernels switched off down to AVX2 or to its baseline
(``NPY_DISABLE_CPU_FEATURES``), OpenBLAS free to pick its kernel or made to take another.

The reference channels that format minor 1 added (``q_ref``, ``qd_ref``, ``qdd_ref``) are left
out of the ``data`` digest and have a digest of their own (``reference``).

A deliberate change of the data (a new channel, another draw order) changes these digests: say
so in the commit and store the new ones, computed by ``digest()`` below."""

import hashlib
import json
import os
from pathlib import Path

import h5py
import numpy as np
import pytest

from hybridmech.sim import libm
from hybridmech.sim.channels import REFERENCE_CHANNELS
from hybridmech.sim.native import fieldbus
from tests.helpers.cli import run_cli

REFERENCE = json.loads(Path(__file__).with_name("reference_digests.json").read_text())
GROUPS = ("data", "episodes", "splits")


def digest(path: Path) -> dict[str, str]:
    """SHA-256 of each group: for every array in name order, its name, dtype and shape, then its
    bytes in C order; ``data`` without the reference channels, which ``reference`` digests."""
    out = {}
    with h5py.File(path, "r") as f:
        parts = {group: (group, sorted(set(f[group]) - set(REFERENCE_CHANNELS))) for group in GROUPS}
        parts["reference"] = ("data", list(REFERENCE_CHANNELS))
        for key, (group, names) in parts.items():
            h = hashlib.sha256()
            for name in names:
                a = np.asarray(f[group][name][()])
                h.update(f"{name} {a.dtype.str} {a.shape}".encode())
                h.update(np.ascontiguousarray(a).tobytes())
            out[key] = h.hexdigest()
    return out


def _dispatched(*levels: str) -> str:
    """numpy's dispatchable CPU features from the first of ``levels`` up (names by numpy version)."""
    from numpy._core._multiarray_umath import __cpu_dispatch__

    order = [
        "X86_V3", "AVX", "F16C", "FMA3", "AVX2",
        "X86_V4", "AVX512F", "AVX512CD", "AVX512_KNL", "AVX512_KNM", "AVX512_SKX", "AVX512_CLX", "AVX512_CNL", "AVX512_ICL", "AVX512_SPR",
    ]  # fmt: skip
    first = min(order.index(level) for level in levels)
    return " ".join(f for f in __cpu_dispatch__ if f not in order or order.index(f) >= first)


# environments that change which kernels numpy and OpenBLAS run; None unsets a variable
CPUS = {
    "native": {},
    "numpy AVX2 at most": {"NPY_DISABLE_CPU_FEATURES": _dispatched("X86_V4", "AVX512F")},
    "numpy baseline": {"NPY_DISABLE_CPU_FEATURES": _dispatched("X86_V3", "AVX")},
    "OpenBLAS free": {"OPENBLAS_CORETYPE": None, "OPENBLAS_L2_SIZE": None},
    "OpenBLAS Prescott": {"OPENBLAS_CORETYPE": "Prescott"},  # SSE3 kernels, which any x86-64 runs
}
# every kernel setting on dof 8 (two loops, every joint kind); dof 10 natively in both loops
CASES = [*((8, "compiled", cpu) for cpu in CPUS), (8, "numpy", "native"), (8, "numpy", "numpy baseline"), (10, "compiled", "native"), (10, "numpy", "native")]


@pytest.mark.parametrize(("dof", "loop", "cpu"), CASES, ids=[f"{dof}-{loop}-{cpu.replace(' ', '-')}" for dof, loop, cpu in CASES])
def test_gen_writes_the_same_arrays_on_every_cpu(tmp_path, dof, loop, cpu):
    env = {k: v for k, v in os.environ.items() if k != "HYBRIDMECH_LOOP"}
    if loop == "numpy":
        env["HYBRIDMECH_LOOP"] = "numpy"
    elif fieldbus.library() is None:
        pytest.skip(f"no compiled loop: {fieldbus.unavailable()}")
    for name, value in CPUS[cpu].items():
        env.pop(name, None) if value is None else env.__setitem__(name, value)
    proc = run_cli("gen", "--dof", dof, "--episodes", 4, "--duration", 2, "--seed", 7, cwd=tmp_path, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert digest(tmp_path / "data" / f"dof{dof}.h5") == REFERENCE["digests"][str(dof)]


def test_the_c_library_and_python_compute_the_same_transcendentals(monkeypatch):
    """libm's two paths, the compiled loop over the C library and Python's math, bit for bit, over
    ordinary, huge, tiny and non-finite arguments."""
    if fieldbus.library() is None:
        pytest.skip(f"no compiled loop: {fieldbus.unavailable()}")
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.uniform(-50, 50, 2000), rng.uniform(0, 1, 2000), [0.0, -0.0, 1e300, -1e300, 1e-310, np.inf, -np.inf, np.nan]])

    def each():
        return [libm.sin(x), libm.cos(x), *(libm.power(x, e) for e in (3, 4, 5, 0.5, -2, 1e3))]

    compiled = each()
    monkeypatch.setattr(fieldbus, "library", lambda: None)
    for c, p in zip(compiled, each(), strict=True):
        assert c.tobytes() == p.tobytes()
