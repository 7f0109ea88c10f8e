"""Nothing changes in the data: ``hybridmech gen --dof 8|10 --episodes 4 --duration 2 --seed 7``
writes arrays bit-identical to what commit d70fb07 wrote, with the compiled loop and with the
numpy one. A SHA-256 per group (every /data channel, /episodes, /splits) is stored beside this
file, in reference_digests.json.

The reference channels that format minor 1 added (``q_ref``, ``qd_ref``, ``qdd_ref``) are left
out of the ``data`` digest, which stays d70fb07's, and have a digest of their own (``reference``),
first stored when they were added.

A deliberate change of the data (a new channel, another draw order) changes these digests: say
so in the commit and store the new ones, computed by ``digest()`` below."""

import hashlib
import json
import os
from pathlib import Path

import h5py
import numpy as np
import pytest

from hybridmech.sim.channels import REFERENCE_CHANNELS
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


@pytest.mark.parametrize("loop", ["as gen picks it", "numpy"])
@pytest.mark.parametrize("dof", [8, 10])
def test_gen_writes_the_arrays_it_always_wrote(tmp_path, dof, loop):
    env = {k: v for k, v in os.environ.items() if k != "HYBRIDMECH_LOOP"}
    if loop == "numpy":
        env["HYBRIDMECH_LOOP"] = "numpy"
    proc = run_cli("gen", "--dof", dof, "--episodes", 4, "--duration", 2, "--seed", 7, cwd=tmp_path, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert digest(tmp_path / "data" / f"dof{dof}.h5") == REFERENCE["digests"][str(dof)]
