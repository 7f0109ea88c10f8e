"""The dataset card (``README.md``) of a LeRobot export: the Hub's YAML header (license, tags,
the parquet files, the ``v3.0`` codebase version) and what a reader needs before downloading it:
the commands that made it, its splits, its schema, how to load and publish it."""

from __future__ import annotations

import json
import re

from hybridmech.core.errors import UserError

LICENSE = re.compile(r"^[a-z0-9][a-z0-9.+-]*$")  # the Hub's license identifiers (apache-2.0, cc-by-4.0, mit, other)
MEANING = {
    "observation.state": "measured q, qd, tau of every joint (what the drives report)",
    "observation.environment_state": "end-effector position and orientation (w, x, y, z), and the reference the controller tracked",
    "action": "the torque command the controller sent (mean over the frame's interval)",
    "observation.applied_command": "the torque the drives applied (the command after bus latency and drops; mean over the interval)",
    "config_index": "the structural configuration (row of meta/hybridmech.json `configs`, with its MJCF)",
    "split_index": "the hybridmech split: 0 train, 1 val, 2 test, 3 ood (held-out configuration)",
    "bus_time": "the drives' sample time since the episode start (1 ms cycles with jitter)",
    "timestamp": "frame_index / fps: the nominal grid LeRobot indexes frames by",
}


def check_license(license: str) -> str:
    if not LICENSE.match(license or ""):
        raise UserError(f"`license` {license!r} is not a license identifier of the Hub; use e.g. apache-2.0, cc-by-4.0, mit or other")
    return license


def card(plan, info: dict, *, name: str, license: str = "apache-2.0", command: str = "", source_command: str = "") -> str:
    """The README.md of a LeRobot export: ``plan`` the exported episodes, ``info`` meta/info.json,
    ``command`` the export command line and ``source_command`` the one that generated the data."""
    meta = plan.metadata
    header = [
        "---",
        f"license: {check_license(license)}",
        "task_categories:",
        "- robotics",
        "tags:",
        *[f"- {tag}" for tag in ("LeRobot", "hybridmech", "mujoco", "simulation", "hybrid-mechanism", info["robot_type"])],
        "configs:",
        "- config_name: default",
        "  data_files: data/*/*.parquet",
        f"codebase_version: {info['codebase_version']}",
        "---",
    ]
    repo = name if "/" in name else f"USER/{name}"  # a Hub repo id has an owner
    made = [f"{source_command or '(the command is not recorded in the source file)'}   # the HDF5 source", command]
    body = [
        f"# {name}",
        "",
        f"{meta['title'] or meta['mechanism']}: {info['total_episodes']} episodes, {info['total_frames']:,} frames at {info['fps']} fps, "
        f"simulated in MuJoCo under a 1 kHz fieldbus control loop by hybridmech and exported in the LeRobot dataset format, "
        f"codebase version **{info['codebase_version']}**. Task: {_task(meta)}.",
        "",
        "## How it was made",
        "",
        "```bash",
        *made,
        "```",
        "",
        f'Source fingerprint `{meta["fingerprint"]}`; export format version {meta["export_format_version"]} (docs/format.md, "Exports").',
        "",
        "## Splits",
        "",
        *_splits(plan, info),
        "",
        "## Schema",
        "",
        "| feature | dtype | shape | meaning |",
        "|---|---|---|---|",
        *[
            f"| `{key}` | {ft['dtype']} | {ft['shape']} | {_meaning(key, meta)} |"
            for key, ft in info["features"].items()
            if key not in ("frame_index", "episode_index", "index", "task_index")
        ],
        "",
        "`frame_index`, `episode_index`, `index` and `task_index` as LeRobot defines them. Units and every configuration's MJCF: `meta/hybridmech.json`.",
        "",
        "## Load and publish",
        "",
        "```python",
        "from lerobot.datasets.lerobot_dataset import LeRobotDataset",
        f'dataset = LeRobotDataset("{name}", root="path/to/this/folder")  # or from the Hub, once published',
        "```",
        "",
        "```bash",
        f"hf upload {repo} path/to/this/folder --repo-type dataset   # huggingface-cli upload on huggingface_hub < 1.0",
        f"hf repos tag create {repo} {info['codebase_version']} --repo-type dataset   # LeRobot loads a Hub dataset by its codebase-version tag",
        "```",
        "",
        "## meta/info.json",
        "",
        "```json",
        json.dumps(info, indent=4),
        "```",
        "",
        "## License",
        "",
        f"`{license}`.",
        "",
    ]
    return "\n".join(header + [""] + body)


def _task(meta: dict) -> str:
    return f"follow the reference motion ({meta['title'] or meta['mechanism']})"


def _splits(plan, info: dict) -> list[str]:
    asked = "only its episodes" if plan.split != "all" else "every episode, all splits in one dataset: train on a `--split train` export"
    held = f"; held-out configurations (ood): {', '.join(map(str, plan.holdout))}" if plan.holdout else ""
    lines = [f"Exported with `--split {plan.split}`: {asked}{held}.", "", "| split | episodes | LeRobot episode range |", "|---|---|---|"]
    for split, span in info["splits"].items():
        start, stop = (int(v) for v in span.split(":"))
        lines.append(f"| {split} | {stop - start} | `{span}` |")
    return lines


def _meaning(key: str, meta: dict) -> str:
    if key == "observation.environment_state":
        return f"{MEANING[key]}: {meta['observation.environment_state']}"
    if key.startswith("observation.exact."):
        name = key.removeprefix("observation.exact.")
        unit = meta["units"].get(name, "").replace("|", " or ")  # hinge|slide units; a bar would end the table cell
        return f"exact `{name}` from the physics ({unit})"
    return MEANING.get(key, "")
