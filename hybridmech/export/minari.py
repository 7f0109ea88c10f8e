"""A Minari dataset written with Minari's own API (``minari.create_dataset_from_buffers``).

One Minari episode per hybridmech episode of the split asked for, in split order (train, val,
test, ood): ``observations`` (n, 3J) the measured state at each of the n frames, ``actions``
(n − 1, A) the command over each interval between them, zero rewards, no termination, truncated at
the end (an episode ends on time), and ``infos`` the extra channels at every frame (n, …) plus
``time``, ``config_index`` and ``split_index`` (per step, so ``minari combine`` keeps them). Each
episode's ``options`` hold its configuration, split and source row; the dataset metadata key
``hybridmech`` holds the joint names, units, splits and every configuration's MJCF. Its
``env_spec`` is ``hybridmech/Fieldbus-v0`` over the same mechanism and scenario, so
``recover_environment()`` gives the environment that reruns its episodes (``gen.env``).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import warnings
from pathlib import Path

import numpy as np

from hybridmech.core import interrupt
from hybridmech.core.errors import UserError
from hybridmech.core.lock import exclusive
from hybridmech.export.episodes import SPLIT_INDEX, Exported, Plan, _installed

# (namespace/…/)name-vN, each part letters, digits, _ and - (not first): what Minari's own
# parse_dataset_id accepts, and nothing that leaves the datasets root as a path ("..", "/x", "a.b")
PART = r"[A-Za-z0-9_][A-Za-z0-9_-]*"
NAME = re.compile(rf"^(?:{PART}/)*{PART}-v\d+$")
MAX_PART = 200  # characters of one part: a folder name, which most file systems cap at 255 bytes


def check_name(name: str) -> None:
    """A one-line UserError unless ``name`` is a Minari dataset id that stays inside its root."""
    ok = bool(NAME.match(name)) and all(len(part) <= MAX_PART for part in name.split("/"))
    if ok:
        try:  # Minari's own rules on top (a namespace of one character is not one, for instance)
            from minari.dataset.minari_dataset import parse_dataset_id
            from minari.namespace import validate_namespace

            namespace, _, _ = parse_dataset_id(name)
            if namespace is not None:
                validate_namespace(namespace)
        except ImportError:  # pragma: no cover  (write() says the package is missing)
            pass
        except (ValueError, TypeError):
            ok = False
    if not ok:
        raise UserError(
            f"{name!r} is not a Minari dataset id; use (namespace/)name-vN of letters, digits, _ and - (namespace at least 2 characters, each part at most {MAX_PART}), e.g. hybridmech/dof7-v0"
        )


def default_name(ds, suffix: str = "") -> str:
    stem = re.sub(r"[^A-Za-z0-9_]+", "_", Path(ds.path).name.removesuffix(".h5")).strip("_") or "dataset"
    return f"hybridmech/{stem}{suffix}-v0"


def _about(about: dict, ds) -> dict:
    """Minari's author, contact and code link (it warns of each one missing): the given ones, or
    the hybridmech release and generating command that made the data."""
    from hybridmech import __version__

    made = str(ds.attrs.get("command", "")) or "hybridmech gen"
    return {
        "author": about.get("author") or "hybridmech",
        "author_email": about.get("author_email") or "not given: set with hybridmech export --author-email",
        "code_permalink": about.get("code_permalink") or f"hybridmech=={ds.attrs.get('hybridmech_version', __version__)} ({made})",
    }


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


def staging_path(where: Path) -> Path:
    """The hidden datasets root a Minari export of ``where`` is written under before it is renamed
    into place (Minari lists no hidden folder)."""
    return where.with_name(f".{where.name}.partial")


def write(ds, plan: Plan, *, name: str | None, root: Path | None, suffix: str = "", about: dict | None = None, on_progress=None) -> Exported:
    """Create Minari dataset ``name`` under ``root``: written whole, with hybridmech's metadata,
    under a hidden staging root beside it (``staging_path``) and renamed into place once complete,
    so an interrupted export leaves nothing that ``minari.load_dataset`` would take as a dataset."""
    minari = _installed("minari", "Minari")
    spaces = _installed("gymnasium.spaces", "Minari")
    from minari.data_collector import EpisodeBuffer
    from minari.storage import get_dataset_path

    from hybridmech.gen.env import spec_for

    name = name or default_name(ds, suffix)
    check_name(name)
    with _root(root):
        base = Path(get_dataset_path()).resolve()  # the datasets root (made if missing, as Minari does)
    where = base.joinpath(*name.split("/"))
    if not where.resolve().is_relative_to(base):  # a namespace folder that links elsewhere
        raise UserError(f"a Minari dataset {name} would be written outside the datasets root {base}; choose another --name")
    staging = staging_path(where)
    with exclusive(where, "export", make_parents=True, elsewhere="another --name"):  # one writer per dataset, before anything is removed or made
        if where.exists():
            raise UserError(f"a Minari dataset {name} already exists at {where}; choose another --name (or version) or delete it")
        shutil.rmtree(staging, ignore_errors=True)  # an interrupted export's
        try:
            buffers, frames = _buffers(ds, plan, EpisodeBuffer, on_progress)
            with _root(staging), warnings.catch_warnings():
                env = spec_for(mechanism=str(ds.attrs["mechanism"]), scenario=str(ds.attrs["scenario"]))
                # no environment where a user's MJCF has moved (then no eval environment either): one line on stderr is for errors
                warnings.filterwarnings("ignore", message="env_spec is None")
                warnings.filterwarnings("ignore", message=r"`eval_env` is set to None")
                J, A = len(plan.joint_names), len(plan.actuator_joints)
                dataset = minari.create_dataset_from_buffers(
                    name,
                    buffers,
                    env=env,  # FieldbusEnv: recover_environment() reruns the episodes through gen's cycle
                    eval_env=env,
                    observation_space=spaces.Box(-np.inf, np.inf, (3 * J,), np.float64),
                    action_space=spaces.Box(-np.inf, np.inf, (A,), np.float64),
                    algorithm_name="hybridmech gen: a simulated controller tracking reference motions over a 1 kHz fieldbus",
                    **_about(about or {}, ds),
                    description=(
                        f"{plan.metadata['title']}: {len(buffers)} episodes ({plan.split} split) at {plan.fps:g} fps exported from {Path(ds.path).name}. "
                        "Observations: measured q, qd, tau of every joint; actions: the controller's torque command (mean over each step). "
                        "infos: the exact channels, config_index and split_index (0 train, 1 val, 2 test, 3 ood) per step. "
                        "Episode options: configuration, split, source row. Metadata key 'hybridmech': joint names, units, splits, MJCF."
                    ),
                )
                dataset.storage.update_metadata({"hybridmech": plan.metadata})
                del dataset
            _publish(staging.joinpath(*name.split("/")), where, name, root)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        shutil.rmtree(staging, ignore_errors=True)
    return Exported("minari", name, where, len(buffers), frames, plan.fps)


def _publish(written: Path, where: Path, name: str, root: Path | None) -> None:
    """Rename the finished dataset ``written`` into place at ``where``, in its namespace."""
    from minari.namespace import create_namespace, list_local_namespaces

    interrupt.check()  # an interrupt that a library callback swallowed: never publish after it
    namespace = name.rpartition("/")[0]
    with _root(root), interrupt.held():
        if namespace and namespace not in list_local_namespaces():
            create_namespace(namespace)  # its namespace_metadata.json, as Minari writes a new one
        os.rename(written, where)


def _buffers(ds, plan: Plan, EpisodeBuffer, on_progress):
    buffers, frames = [], 0
    for i, (row, split) in enumerate(zip(plan.rows, plan.splits, strict=True)):
        ep = plan.episode(ds, row)
        n = len(ep["time"])
        infos = {"time": ep["time"], **{c: ep[c] for c in plan.extra}}
        infos |= {"config_index": np.full(n, plan.config_of(ds, row), np.int64), "split_index": np.full(n, SPLIT_INDEX[split], np.int64)}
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
    return buffers, frames
