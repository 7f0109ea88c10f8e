"""Small generator runs: the scenario the generator, simulation and dataset tests share, and
every array of a file (to compare two runs bit for bit)."""

import h5py

from hybridmech.sim.scenario import load

SMALL = {"episodes": 6, "duration_s": 2.0, "chunk_episodes": 2}


def small(**changes):
    """The default scenario cut down to ``SMALL`` (and ``changes``)."""
    return load().replace(**{**SMALL, **changes})


def small_toml(path):
    """``SMALL`` as a scenario file at ``path``, for runs through the CLI."""
    path.write_text(f"episodes = {SMALL['episodes']}\nduration_s = {SMALL['duration_s']}\nchunk_episodes = {SMALL['chunk_episodes']}\n")
    return path


def arrays(path):
    """Every array of the dataset at ``path``: /data, /episodes, /stats and /splits."""
    with h5py.File(path) as f:
        out = {f"data/{k}": f["data"][k][:] for k in f["data"]}
        out |= {f"episodes/{k}": f["episodes"][k][:] for k in f["episodes"]}
        out |= {f"stats/{c}/{k}": f["stats"][c][k][()] for c in f["stats"] for k in f["stats"][c]}
        out |= {f"splits/{k}": f["splits"][k][:] for k in f["splits"]}
    return out
