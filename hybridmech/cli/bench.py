"""``hybridmech bench SUITE``: run a benchmark suite of ``benchmarks/`` and write its results."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from hybridmech.cli.common import complete_shipped, console, shipped


def register(app: typer.Typer) -> None:
    app.command("bench")(bench)


def bench(
    suite: Annotated[
        str,
        typer.Argument(
            metavar="SUITE",
            help=f"A suite of benchmarks/ ({', '.join(shipped('benchmarks'))}), 'all', or a settings file of the same form.",
            autocompletion=complete_shipped("benchmarks", "all"),
        ),
    ],
    quick: Annotated[bool, typer.Option("--quick", help="The few-minute form of the suite.")] = False,
    out: Annotated[Path | None, typer.Option("--out", help="Results folder (default runs/bench).")] = None,
    cell: Annotated[
        str | None,
        typer.Option(
            "--cell", help="Reproduce one cell of the ablation suite (its name in summary.json's `cells`), e.g. full-h50-forecast-s3-lr0.001."
        ),
    ] = None,
):
    """Run a benchmark suite; writes SUITE.json and SUITE.md (and plots) into the results folder."""
    from hybridmech import bench as suites

    out = out or Path("runs") / "bench"
    for result in suites.run(suite, quick=quick, out=out, cell=cell):
        console.print(result.summary)
        console.print(f"wrote {out / (result.suite + '.md')} and {out / (result.suite + '.json')}")
