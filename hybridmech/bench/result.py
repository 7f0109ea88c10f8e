"""A suite's result, and the JSON and markdown files the runner writes of it, headed by the
command, the versions and the machine."""

from __future__ import annotations

import json
import os
import platform
import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path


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
