"""``summary.json``: every published comparison in one machine-readable file (schema in
``docs/benchmarks.md``), written section by section as the suites that make them finish:
``ablation``, ``paired`` and ``data_scarce`` from the ablation suite, ``disturbance`` from the
disturbance suite. A suite's rerun replaces its own sections and leaves the others."""

from __future__ import annotations

import json
from pathlib import Path

from hybridmech.bench.result import Result, machine

SECTIONS = {"ablation": ("ablation", "paired", "data_scarce"), "disturbance": ("disturbance",)}


def sections_of(result: Result) -> dict[str, list]:
    """The summary sections ``result`` makes (none for most suites)."""
    if result.suite == "ablation":
        return {k: result.data["summary"][k] for k in SECTIONS["ablation"]}
    if result.suite == "disturbance":
        return {"disturbance": result.data["summary_rows"]}
    return {}


def update(path: Path, result: Result) -> None:
    """Merge ``result``'s sections into the summary at ``path`` (written atomically)."""
    sections = sections_of(result)
    if not sections:
        return
    try:
        current = json.loads(path.read_text())
    except (OSError, ValueError):
        current = {}
    current.update(sections)
    current["machine"] = machine()
    current.setdefault("sources", {})[result.suite] = f"{result.suite}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(current, indent=1, allow_nan=False, default=float))
    tmp.replace(path)
