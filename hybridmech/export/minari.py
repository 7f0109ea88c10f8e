"""A Minari dataset written with Minari's own API (``minari.create_dataset_from_buffers``).

One Minari episode per hybridmech episode, in split order (train, val, test): ``observations``
(n, 3J) the measured state at each of the n frames, ``actions`` (n − 1, A) the command over each
interval between them, zero rewards, no termination, truncated at the end (an episode ends on
time), and ``infos`` the extra channels at every frame (n, …) plus ``time``. Each episode's
``options`` hold its configuration, split and source row; the dataset metadata key
``hybridmech`` holds the joint names, units, splits and every configuration's MJCF.
"""

from __future__ import annotations

import contextlib
import os
import re
import warnings
from pathlib import Path

import numpy as np

from hybridmech.core.errors import UserError
from hybridmech.export.episodes import Exported, Plan, _installed

NAME = re.compile(r"^([A-Za-z0-9_.-]+/)?([A-Za-z0-9_.-]+/)?[A-Za-z0-9_.]+(-v\d+)$")


def default_name(ds) -> str:
    stem = re.sub(r"[^A-Za-z0-9_]+", "_", Path(ds.path).name.removesuffix(".h5")).strip("_") or "dataset"
    return f"hybridmech/{stem}-v0"


@contextlib.contextmanager
def _root(root: Path | None):
    """Minari finds its datasets through MINARI_DATASETS_PATH: point it at ``root`` for the write."""
    if root is None:
        yield
        return
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(Path(root).resolve())
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = before


def write(ds, plan: Plan, *, name: str | None, root: Path | None, on_progress=None) -> Exported:
    minari = _installed("minari", "Minari")
    spaces = _installed("gymnasium.spaces", "Minari")
    from minari.data_collector import EpisodeBuffer

    name = name or default_name(ds)
    if not NAME.match(name):
        raise UserError(f"{name!r} is not a Minari dataset id; use (namespace/)name-vN, e.g. hybridmech/dof7-v0")
    J, A = len(plan.joint_names), len(plan.actuator_joints)
    buffers, frames = [], 0
    for i, (row, split) in enumerate(zip(plan.rows, plan.splits, strict=True)):
        ep = plan.episode(ds, row)
        n = len(ep["time"])
        infos = {"time": ep["time"], **{c: ep[c] for c in plan.extra}}
        truncations = np.zeros(n - 1, bool)
        truncations[-1] = True
        options = {
            "config": plan.config_of(ds, row),
            "split": split,
            "source_row": int(row),
            "source_episode": int(ds.episodes.index[row]),
            "family": ds.episodes.family[row],
        }
        buffers.append(
            EpisodeBuffer(
                id=i,
                options=options,
                observations=ep["state"],
                actions=ep["action"][:-1],
                rewards=np.zeros(n - 1),
                terminations=np.zeros(n - 1, bool),
                truncations=truncations,
                infos=infos,
            )
        )
        frames += n
        if on_progress is not None:
            on_progress(i + 1, len(plan.rows))
    with _root(root):
        from minari.storage import get_dataset_path

        where = Path(get_dataset_path(name))
        if where.exists():
            raise UserError(f"a Minari dataset {name} already exists at {where}; choose another --name (or version) or delete it")
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="env_spec is None")  # offline data: there is no gymnasium environment
            dataset = minari.create_dataset_from_buffers(
                name,
                buffers,
                observation_space=spaces.Box(-np.inf, np.inf, (3 * J,), np.float64),
                action_space=spaces.Box(-np.inf, np.inf, (A,), np.float64),
                algorithm_name="hybridmech gen: a simulated controller tracking reference motions over a 1 kHz fieldbus",
                author="hybridmech",
                description=(
                    f"{plan.metadata['title']}: {len(buffers)} episodes at {plan.fps:g} fps exported from {Path(ds.path).name}. "
                    "Observations: measured q, qd, tau of every joint; actions: the controller's torque command (mean over each step). "
                    "infos: the exact channels. Episode options: configuration, split, source row. Metadata key 'hybridmech': joint names, units, splits, MJCF."
                ),
            )
        dataset.storage.update_metadata({"hybridmech": plan.metadata})
        path = Path(dataset.storage.data_path).parent
    return Exported("minari", name, path, len(buffers), frames, plan.fps)
