"""Benchmark suites: ``benchmarks/<suite>.toml`` holds the settings (typed in ``settings``), a
module here the code.

``_suites`` is the registry (a plain dict); every suite returns a ``Result`` that the runner
writes as JSON and markdown, headed by the command, the versions and the machine, and the
``ablation`` and ``disturbance`` suites' rows go into ``summary.json`` (``summary``), one
machine-readable file of every published comparison.
"""

from __future__ import annotations

from pathlib import Path

from hybridmech.bench.result import Result, machine, write
from hybridmech.core.errors import UserError

__all__ = ["Result", "machine", "run", "write"]


def _suites() -> dict:
    """Every suite, in the order ``all`` runs them (ablation first: disturbance and physics reuse its runs)."""
    from hybridmech.bench import ablation, disturbance, gen, latency, loader, physics, train_speed

    return {
        "gen": gen.run,
        "loader": loader.run,
        "train": train_speed.run,
        "ablation": ablation.run,
        "disturbance": disturbance.run,
        "physics": physics.run,
        "latency": latency.run,
    }


def run(suite: str, *, quick: bool, out: Path, cell: str | None = None) -> list[Result]:
    """Run ``suite`` (a name, a settings file's path, or 'all') and write its results into ``out``;
    ``cell`` (ablation only): reproduce that one cell of the suite, by the name summary.json gives."""
    from hybridmech.bench import settings, summary

    suites = _suites()
    if suite == "all":
        files = [(name, name) for name in suites]
    elif suite in suites or Path(suite).suffix == ".toml" or Path(suite).exists():
        files = [settings.suite_file(suite)]
    else:
        raise UserError(f"unknown benchmark suite {suite!r}; choose one of: {', '.join([*suites, 'all'])}, or give a settings file")
    chosen = [(name, settings.load(str(path), quick)) for name, path in files]  # every file checked before anything runs
    if cell is not None:
        if [name for name, _ in chosen] != ["ablation"]:
            raise UserError("`--cell` reproduces one cell of the ablation suite: give `bench ablation --cell NAME`")
        from hybridmech.bench.cells import Cell

        Cell.parse(cell)  # a malformed name fails before any data is made
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for name, suite_settings in chosen:
        if cell is not None:
            result = suites[name](suite_settings, out=out, quick=quick, only=cell)
            result.suite = "ablation-cell"
        else:
            result = suites[name](suite_settings, out=out, quick=quick)
            summary.update(out / "summary.json", result)
        write(result, out, quick=quick)
        results.append(result)
    return results
