"""Benchmark suites: ``benchmarks/<suite>.toml`` holds the settings, a module here the code.

``SUITES`` is the registry (a plain dict); every suite returns a ``Result`` that the runner
writes as JSON and markdown, headed by the command, the versions and the machine.
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from hybridmech.core.errors import UserError
from hybridmech.core.resources import named_file


@dataclass
class Result:
    suite: str
    summary: str  # one paragraph: what was measured and the verdict
    tables: dict[str, list[dict]]  # caption -> rows (dicts of column -> value)
    data: dict = field(default_factory=dict)  # raw numbers
    plots: list[str] = field(default_factory=list)  # PNG file names written into the out dir


def machine() -> dict:
    import mujoco
    import numpy

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "mujoco": mujoco.__version__,
        "numpy": numpy.__version__,
        "platform": platform.platform(),
    }
    from hybridmech import __version__

    info["hybridmech"] = __version__
    try:  # torch is optional for the generator suites
        import torch

        info["torch"] = torch.__version__
        info["gpu"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
    except ImportError:
        info["gpu"] = "unknown (torch not installed)"
    return info


def settings(suite: str, quick: bool) -> dict:
    path = named_file("benchmarks", suite, ".toml")
    table = tomllib.loads(path.read_text())
    mode = "quick" if quick else "full"
    if mode not in table:
        raise UserError(f"{path}: no [{mode}] table")
    return table[mode]


def _suites() -> dict:
    """Every suite, in the order ``all`` runs them (ablation first: disturbance and physics reuse its runs)."""
    from hybridmech.bench import ablation, disturbance, gen, latency, loader, physics

    return {
        "gen": gen.run,
        "loader": loader.run,
        "ablation": ablation.run,
        "disturbance": disturbance.run,
        "physics": physics.run,
        "latency": latency.run,
    }


def run(suite: str, *, quick: bool, out: Path) -> Result:
    suites = _suites()
    if suite not in suites and suite != "all":
        raise UserError(f"unknown benchmark suite {suite!r}; choose one of: {', '.join([*suites, 'all'])}")
    out.mkdir(parents=True, exist_ok=True)
    names = list(suites) if suite == "all" else [suite]
    results = []
    for name in names:
        result = suites[name](settings(name, quick), out=out, quick=quick)
        write(result, out, quick=quick)
        results.append(result)
    return results


def write(result: Result, out: Path, *, quick: bool) -> None:
    command = " ".join(shlex.quote(a) for a in ["hybridmech", *sys.argv[1:]])
    header = {"command": command, "quick": quick, "machine": machine()}
    (out / f"{result.suite}.json").write_text(
        json.dumps({**header, "summary": result.summary, "tables": result.tables, "data": result.data, "plots": result.plots}, indent=2)
    )
    lines = [
        f"# `{result.suite}` benchmark",
        "",
        f"Command: `{command}`",
        "",
        "Machine: " + ", ".join(f"{k} {v}" for k, v in header["machine"].items()),
        "",
        result.summary,
        "",
    ]
    for caption, rows in result.tables.items():
        if not rows:
            continue
        columns = list(rows[0])
        lines += [f"**{caption}**", "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
        lines += ["| " + " | ".join(str(row[c]) for c in columns) + " |" for row in rows]
        lines.append("")
    lines += [f"![{p}]({p})" for p in result.plots]
    (out / f"{result.suite}.md").write_text("\n".join(lines) + "\n")
