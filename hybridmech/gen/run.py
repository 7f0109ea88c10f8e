"""``hybridmech gen``: structural configurations × episodes → one crash-safe HDF5 file.

Episodes are simulated in fixed chunks (``plan.chunk_sizes``: ``scenario.chunk_episodes``,
tapering towards the end), so every array depends only on the scenario, the seed and the
episode index: 1 worker or 8 give the same file. Each worker writes its chunk's bytes into the
pre-laid-out ``OUT.partial`` (``data.writer``) and the journal records the chunk once its data
is on disk; rerunning the same command skips the journaled chunks. The last step writes the
episode table, statistics and splits, sets the complete flag and renames the file into place.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import shlex
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from hybridmech.core.errors import UserError
from hybridmech.data import open_dataset, writer
from hybridmech.data.schema import Layout
from hybridmech.gen import journal
from hybridmech.gen.disk import check_size, no_space, writable_bytes
from hybridmech.gen.lock import exclusive
from hybridmech.gen.plan import chunk_size, chunk_sizes, configurations, fingerprint
from hybridmech.gen.runners import check_backend, run_local, run_ray
from hybridmech.gen.workers import adopt, pooled_stats
from hybridmech.sim.episodes import tasks_for
from hybridmech.sim.native import fieldbus
from hybridmech.sim.scenario import Scenario

RUNNERS = {"local": run_local, "ray": run_ray}


@dataclass
class Summary:
    out: Path
    episodes: int
    diverged: int
    configurations: int
    frames: int
    sim_steps: int
    seconds: float
    bytes: int
    resumed_chunks: int = 0
    already_complete: bool = False

    @property
    def steps_per_second(self) -> float:
        return self.sim_steps / max(self.seconds, 1e-9)


def generate(
    *,
    dof: int | None,
    model: str | None,
    scenario: Scenario,
    out: Path,
    workers: int | None = None,
    backend: str = "local",
    address: str | None = None,
    command: str | None = None,
    on_progress=None,
    repeated_configurations: bool = False,
) -> Summary:
    """Generate (or resume, or recognise as done) the dataset ``out``.

    ``repeated_configurations`` keeps variants that compile to an earlier configuration's model
    (refused otherwise): for a paired twin that runs the nominal structure under every index.

    ``backend`` "local" runs chunks in a process pool of ``workers`` (all cores by default);
    "ray" runs them as Ray tasks, on a local Ray instance or the cluster at ``address`` (whose
    workers must see ``out``'s folder). ``on_progress(done_episodes, total_episodes, sim_steps)``
    is called as work finishes (about five times a second locally)."""
    out = Path(out)
    fieldbus.library()  # built once here, before the workers load it
    try:
        _check_out(out)
        with exclusive(out):  # one writer per output, for the whole run
            return _generate(dof, model, scenario, out, workers, backend, address, command, on_progress, repeated_configurations)
    except OSError as exc:
        if not no_space(exc):
            raise UserError(f"{out}: cannot write it ({_os_reason(exc)}); choose another `out`") from None
        raise UserError(
            f"{out}: no space left on device in {out.parent.resolve()}; free some space and rerun the same command (finished chunks are kept: it resumes)"
        ) from None


def _check_out(out: Path) -> None:
    """UserError for an ``out`` that cannot be a file in an existing folder."""
    if out.is_dir() or not out.name:
        raise UserError(f"`out` {out} is a folder; give a file name such as {out / 'data.h5'}")
    for suffix in (".partial", ".journal", ".lock"):  # the names of gen's own working files
        if out.name.endswith(suffix):
            raise UserError(
                f"`out` {out} ends in {suffix}, which gen keeps for its working files; choose another name, such as {out.name.removesuffix(suffix).removesuffix('.h5') or 'data'}.h5"
            )
    if not out.parent.is_dir():
        raise UserError(f"{out}: folder {out.parent} does not exist; create it or choose another `out`")
    if not os.access(out.parent, os.W_OK | os.X_OK):
        raise UserError(f"{out}: folder {out.parent} is not writable; choose another `out`")


def _os_reason(exc: OSError) -> str:
    """An OSError in a few words: its strerror and file, or the first line of the HDF5 library's text."""
    if exc.strerror:
        return f"{exc.strerror}: {exc.filename}" if exc.filename else exc.strerror
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return lines[0] if lines else type(exc).__name__


@dataclass(frozen=True)
class _Run:
    """One run's fixed parts: what it writes where, and in which chunks."""

    out: Path
    partial: Path
    journal: Path
    scenario: Scenario
    configs: list
    tasks: list
    chunks: list  # of task lists
    sizes: list[int]
    fingerprint: str
    command: str


def _generate(dof, model, scenario: Scenario, out: Path, workers, backend, address, command, on_progress, repeated_configurations) -> Summary:
    started = time.perf_counter()
    check_backend(backend, address)
    configs = configurations(dof, model, scenario, check_repeats=not repeated_configurations)
    partial, journal_path = out.with_name(out.name + ".partial"), out.with_name(out.name + ".partial.journal")
    # before any per-episode table: an extra zero in --episodes is a message, not an exhausted memory
    check_size(out, scenario, configs[0], workers, fresh=not (partial.exists() and journal_path.exists()) and not out.exists())
    tasks = tasks_for(scenario)
    sizes = chunk_sizes(len(tasks), chunk_size(scenario, configs[0]))
    run = _Run(
        out=out,
        partial=partial,
        journal=journal_path,
        scenario=scenario,
        configs=configs,
        tasks=tasks,
        chunks=[tasks[a:b] for a, b in itertools.pairwise(itertools.accumulate(sizes, initial=0))],
        sizes=sizes,
        fingerprint=fingerprint(scenario, configs),
        command=command or " ".join(shlex.quote(a) for a in ["hybridmech", *sys.argv[1:]]),
    )
    if out.exists():
        return _already_done(run, started)
    layout, done = _start_or_resume(run)
    resumed = len(done)
    pending = [(k, c) for k, c in enumerate(run.chunks) if k not in done]
    workers = max(1, min(workers or os.cpu_count() or 1, len(pending) or 1))

    episodes_done = sum(len(run.chunks[k]) for k in done)
    steps_done = 0
    init = (dof, str(model) if model else None, scenario.to_json(), run.partial, layout)
    adopt(init, scenario, configs)  # workers that fork from here start with it
    for k, results, steps in RUNNERS[backend](pending, init, workers=workers, address=address):
        if k is not None:  # (None, None, steps) is a progress heartbeat
            journal.append(run.journal, {"chunk": k, "results": results})
            done[k] = results
            episodes_done += len(run.chunks[k])
        steps_done = steps if steps is not None else steps_done + len(run.chunks[k]) * scenario.cycles * scenario.fieldbus.substeps
        if on_progress:
            on_progress(episodes_done, len(tasks), steps_done)
    results = [r for k in range(len(run.chunks)) for r in done[k]]
    _finish(run, layout, results)
    valid = sum(r["status"] == "ok" for r in results)
    return Summary(
        out, valid, len(tasks) - valid, len(configs), valid * scenario.cycles, steps_done, time.perf_counter() - started, out.stat().st_size, resumed
    )


def _already_done(run: _Run, started: float) -> Summary:
    """``out`` exists: the same run's finished file (a Summary of it), or a refusal."""
    out = run.out
    try:
        with open_dataset(out) as existing:
            same = existing.attrs.get("fingerprint") == run.fingerprint
            valid = int(existing.episodes.valid.sum())
    except UserError as exc:
        raise UserError(
            f"{out} already exists and is not a usable dataset ({str(exc).removeprefix(f'{out}: ')}); choose another `out` or delete it"
        ) from None
    if not same:
        raise UserError(f"{out} already exists and holds another dataset; choose another `out` or delete it")
    # a run killed between its rename and its clean-up leaves these behind
    if run.journal.exists() and journal.read(run.journal, run.fingerprint, run.sizes) is not None:
        for leftover in (run.journal, run.partial, writer.compact_path(run.partial)):
            leftover.unlink(missing_ok=True)
    n = len(run.tasks)
    elapsed = time.perf_counter() - started
    return Summary(out, valid, n - valid, len(run.configs), valid * run.scenario.cycles, 0, elapsed, out.stat().st_size, already_complete=True)


def _start_or_resume(run: _Run) -> tuple[Layout, dict[int, list[dict]]]:
    """The partial file's layout and the chunks its journal has finished: laid out afresh, or
    read back from a resumable run of the same fingerprint."""
    # an empty journal: the run was killed while starting (before its header was written)
    started_before = run.journal.exists() and run.partial.exists() and run.journal.stat().st_size > 0
    done = journal.read(run.journal, run.fingerprint, run.sizes) if started_before else None
    if done is not None:
        layout = Layout(**journal.header(run.journal)["layout"])
        damage = writer.resumable(run.partial, layout)
        if damage:
            raise UserError(f"{run.partial} is damaged ({damage}) and cannot be resumed; delete it and {run.journal.name}, and rerun")
        return layout, done
    if started_before:
        raise UserError(
            f"{run.partial} belongs to another run (different scenario, seed or model); delete it and {run.journal.name}, or choose another `out`"
        )
    configs = run.configs
    layout = writer.create(
        run.partial,
        mechanism=configs[0],
        configs=configs,
        scenario=run.scenario,
        episodes=len(run.tasks),
        command=run.command,
        attrs={"fingerprint": run.fingerprint},
    )
    need, free = writable_bytes(run.partial), shutil.disk_usage(run.partial.parent).free
    if need > free:
        run.partial.unlink()
        raise UserError(
            f"{run.out}: needs {need / 1e6:.1f} MB more on disk, {free / 1e6:.1f} MB are free in {run.out.parent.resolve()}; free space, or choose another `out`, fewer `episodes` or a shorter `duration_s`"
        )
    journal.write_header(run.journal, {"fingerprint": run.fingerprint, "chunks": run.sizes, "layout": dataclasses.asdict(layout)})
    return layout, {}


def _finish(run: _Run, layout: Layout, results: list[dict]) -> None:
    """The episode table, statistics, splits and checksums written, the file renamed into place,
    the journal removed; an all-diverged run removes its files and says why instead."""
    if not any(r["status"] == "ok" for r in results):
        # an empty dataset helps nobody: say why, and leave the folder as it was
        run.partial.unlink(missing_ok=True)
        run.journal.unlink(missing_ok=True)
        raise UserError(
            f"{run.out}: all {len(results)} episodes diverged (episode {run.tasks[0].index}: {results[0]['reason']}); nothing was written: "
            "the scenario is unstable, lower controller.bandwidth_hz or fieldbus.cycle_s, or check the perturbations"
        )
    stats = pooled_stats([r for r in results if r["status"] == "ok"])
    final = writer.finalize(
        run.partial, layout, scenario=run.scenario, configs=run.configs, tasks=run.tasks, results=results, stats=stats,
        attrs={"fingerprint": run.fingerprint}, command=run.command,
    )  # fmt: skip
    os.replace(final, run.out)
    run.journal.unlink(missing_ok=True)
    if final != run.partial:
        run.partial.unlink(missing_ok=True)
