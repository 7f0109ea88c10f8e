"""``hybridmech gen | info | verify``: make datasets and look inside them."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table
from rich.text import Text

from hybridmech.cli.common import (
    Backend,
    Dof,
    ModelPath,
    ProgressLines,
    complete_shipped,
    console,
    err_console,
    pick_mechanism,
    progress_bar,
    shipped,
)
from hybridmech.core.errors import UserError

Data = Annotated[Path, typer.Argument(metavar="DATA", help="A dataset written by hybridmech gen.")]


def register(app: typer.Typer) -> None:
    app.command("gen")(gen)
    app.command("info")(info)
    app.command("verify")(verify)


def gen(
    dof: Dof = None,
    model: ModelPath = None,
    scenario: Annotated[
        str,
        typer.Option(
            "--scenario",
            help=f"A scenario of generators/ by name ({', '.join(shipped('generators'))}) or a TOML path.",
            autocompletion=complete_shipped("generators"),
        ),
    ] = "default",
    episodes: Annotated[int | None, typer.Option("--episodes", help="Number of episodes (default: the scenario's).")] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Seed (default: the scenario's).")] = None,
    duration: Annotated[
        float | None,
        typer.Option("--duration", help="Seconds per episode (default: the scenario's; one at or below its motion.ramp_s also halves the ramp)."),
    ] = None,
    workers: Annotated[int | None, typer.Option("--workers", help="Processes (default: all cores). Results do not depend on it.")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Output file (default: data/dofN.h5 or data/MODEL.h5).")] = None,
    backend: Annotated[Backend, typer.Option("--backend", help="local (process pool) or ray (needs hybridmech[cluster]).")] = "local",
    address: Annotated[
        str | None,
        typer.Option(
            "--address",
            help="Ray cluster address HOST:PORT, or auto for the cluster started on this machine (default: RAY_ADDRESS, else a new local Ray instance).",
        ),
    ] = None,
    pack: Annotated[bool, typer.Option("--pack", help="At the end, rewrite the file chunked and compressed (hybridmech pack).")] = False,
):
    """Simulate episodes under the 1 kHz fieldbus loop and write one HDF5 dataset (resumable)."""
    from hybridmech.gen import generate
    from hybridmech.sim import scenario as scenarios
    from hybridmech.sim.native import fieldbus

    dof, model = pick_mechanism(dof, model)
    if workers is not None and workers < 1:
        raise UserError("--workers must be ≥ 1")
    if episodes is not None and episodes < 1:
        raise UserError("--episodes must be ≥ 1")
    sc = scenarios.load(scenario)
    if duration is not None and 0 < duration <= sc.motion.ramp_s:  # a short run ramps in over half of it
        err_console.print(
            f"note: --duration {duration:g} s is not longer than the scenario's motion.ramp_s ({sc.motion.ramp_s:g} s): ramping in over {duration / 2:g} s",
            soft_wrap=True,
        )
        sc = sc.replace(motion=dataclasses.replace(sc.motion, ramp_s=duration / 2))
    sc = scenarios.validate(sc.replace(episodes=episodes, seed=seed, duration_s=duration), f"scenario {scenario}")
    if out is None:
        out = Path("data") / (f"dof{dof}.h5" if model is None else f"{Path(model).stem}.h5")
        out.parent.mkdir(exist_ok=True)
    if fieldbus.library() is None and not fieldbus.unavailable().startswith("HYBRIDMECH_LOOP"):
        err_console.print(
            f"note: no compiled fieldbus loop ({fieldbus.unavailable()}): generating with the numpy loop, the same data more slowly; install a C compiler (cc) for it"
        )
    total_steps = sc.episodes * sc.cycles * sc.fieldbus.substeps
    started = time.perf_counter()
    with Progress(
        TextColumn("[bold]gen[/]"),
        BarColumn(),
        TextColumn("{task.fields[episodes]}"),
        TextColumn("{task.fields[rate]}"),
        TimeElapsedColumn(),
        console=err_console,
        transient=True,
        disable=not err_console.is_terminal,  # in a log or a pipe: no bar, and no blank line where it was
        # locally no refresh thread, so the workers fork straight from here (generate._start_method):
        # the local backend reports progress at least every 0.2 s; Ray's only as chunks finish
        auto_refresh=backend != "local",
    ) as bar:
        task = bar.add_task("gen", total=total_steps, episodes="", rate="")
        lines = None if err_console.is_terminal else ProgressLines("gen: episodes")  # a log gets a line every few seconds

        def progress(done, total, steps):
            elapsed = max(time.perf_counter() - started, 1e-9)
            bar.update(task, completed=steps, episodes=f"episodes {done}/{total}", rate=f"{steps / elapsed / 1e3:.0f}k sim-steps/s", refresh=True)
            if lines:
                lines(done, total, f"{steps / elapsed / 1e3:.0f}k sim-steps/s")

        summary = generate(dof=dof, model=model, scenario=sc, out=out, workers=workers, backend=backend, address=address, on_progress=progress)
    if summary.already_complete:
        console.print(f"{out} is already complete (same scenario, seed and model): nothing to do")
        _pack_after_gen(out, pack)
        return
    table = Table(title=f"generated {out}", show_header=False)
    for key, value in (
        ("episodes", f"{summary.episodes} written, {summary.diverged} diverged/rejected"),
        ("configurations", _configurations(summary)),
        ("frames", f"{summary.frames:,} at {1 / sc.fieldbus.cycle_s:g} Hz ({summary.frames * sc.fieldbus.cycle_s:.0f} s of motion)"),
        (
            "throughput",
            f"{summary.steps_per_second / 1e3:.0f}k sim-steps/s over {summary.seconds:.1f} s"
            + (f" (resumed {summary.resumed_chunks} chunks)" if summary.resumed_chunks else ""),
        ),
        ("file", f"{summary.bytes / 1e6:.1f} MB at {out}"),
    ):
        table.add_row(key, value)
    console.print(table)
    _pack_after_gen(out, pack)


def _pack_after_gen(out: Path, pack: bool) -> None:
    """``gen --pack``: ``hybridmech pack OUT``, unless the file is packed already."""
    if pack:
        from hybridmech.cli.export import pack_after_gen

        pack_after_gen(out)


def _configurations(summary) -> str:
    """The summary's configurations row: their number, and any that got no episode."""
    from hybridmech.data import open_dataset

    with open_dataset(summary.out) as ds:
        empty = [k for k, n in enumerate(ds.episodes_per_config()) if n == 0]
    if not empty:
        return str(summary.configurations)
    why = (
        f"episodes go to the configurations in turn: give --episodes ≥ {summary.configurations}"
        if summary.episodes + summary.diverged < summary.configurations
        else "its episodes diverged"
    )
    return f"{summary.configurations}; configuration {', '.join(map(str, empty))} got no episode ({why})"


def info(data: Data):
    """Schema, composition and statistics of a dataset (the paper's Tables 1 and 3)."""
    from hybridmech.data import open_dataset

    with open_dataset(data) as ds:
        a = ds.attrs
        console.print(Text.assemble((str(data), "bold"), f": {a['mechanism']} — {a['title']}"))
        console.print(
            f"format {a['format']} v{a['format_version']}.{int(a.get('format_minor', 0))}, hybridmech {a['hybridmech_version']}, MuJoCo {a['mujoco_version']}, numpy {a['numpy_version']}"
        )
        console.print(
            f"joints (J={ds.joints}): " + ", ".join(f"{n}{'' if act else ' (passive)'}" for n, act in zip(ds.joint_names, ds.actuated, strict=True))
        )
        _composition(ds)
        _modal_stats(ds)
        schema = Table("channel", "shape", "unit", "meaning", title="schema (per frame)")
        for c in ds.schema:
            schema.add_row(c["name"], "×".join(map(str, c["shape"])) or "scalar", c["unit"], c["description"])
        console.print(schema)


def _composition(ds) -> None:
    e = ds.episodes
    K = ds.frames_per_episode
    t = Table("split", "episodes", "frames", "windows (T_in=40, H=10 at 100 Hz)", "configurations", "joints", title="composition (Table 3)")
    decim = max(1, int(round(0.01 / float(ds.attrs["cycle_s"]))))
    per_episode = max(0, K // decim - 50 + 1)
    for name in ("train", "val", "test"):
        mask = ds.split(name)
        t.add_row(
            name,
            str(int(mask.sum())),
            f"{int(mask.sum()) * K:,}",
            f"{int(mask.sum()) * per_episode:,}",
            str(len(set(e.config[mask].tolist()))),
            str(ds.joints),
        )
    console.print(t)
    diverged = int(ds.attrs.get("diverged", 0))
    configs = Table(
        "config", "id", "perturbation", "episodes", title=f"structural configurations ({diverged} episodes diverged and were not written)"
    )
    for k in range(ds.configs):
        g = ds.file["configs"][str(k)]
        perts = ", ".join(p["text"] for p in json.loads(g.attrs["perturbations"])) or "nominal"
        configs.add_row(str(k), g.attrs["config_id"], perts, str(int((e.config == k).sum())))
    console.print(configs)


def _modal_stats(ds) -> None:
    t = Table("modality", "unit", "mean", "std", "max", "min", "mean |x|", title="measured signals of the actuated joints (Table 1)")
    act = ds.actuated
    for name, label, unit, scale in (
        ("q", "joint angle", "deg", np.rad2deg(1)),
        ("qd", "joint velocity", "deg/s", np.rad2deg(1)),
        ("tau", "driving torque", "N·m", 1.0),
    ):
        s = ds.stats(name)
        mean, std = s["mean"][act] * scale, s["std"][act] * scale
        pooled_mean = mean.mean()
        pooled_std = np.sqrt(np.mean(std**2 + (mean - pooled_mean) ** 2))
        abs_mean = _mean_abs(ds, name, act) * scale
        t.add_row(
            label,
            unit,
            f"{pooled_mean:.2f}",
            f"{pooled_std:.2f}",
            f"{(s['max'][act] * scale).max():.2f}",
            f"{(s['min'][act] * scale).min():.2f}",
            f"{abs_mean:.2f}",
        )
    console.print(t)
    per_joint = Table(
        "joint", "angle mean ± std [deg]", "velocity std [deg/s]", "torque mean ± std [N·m]", title="per joint (exact statistics over all frames)"
    )
    q, qd, tau = ds.stats("q"), ds.stats("qd"), ds.stats("tau")
    for j, name in enumerate(ds.joint_names):
        per_joint.add_row(
            name,
            f"{np.rad2deg(q['mean'][j]):+.2f} ± {np.rad2deg(q['std'][j]):.2f}",
            f"{np.rad2deg(qd['std'][j]):.2f}",
            f"{tau['mean'][j]:+.3f} ± {tau['std'][j]:.3f}",
        )
    console.print(per_joint)


def _mean_abs(ds, name, act) -> float:
    channel = ds.channel(name)
    total, count = 0.0, 0
    for start in range(0, channel.shape[0], 1 << 17):
        block = channel[start : start + (1 << 17)][:, act]
        total += np.abs(block).sum()
        count += block.size
    return total / max(count, 1)


def verify(
    data: Data,
    episodes: Annotated[int, typer.Option("--episodes", help="Episodes to replay.")] = 8,
    frames: Annotated[int, typer.Option("--frames", help="Frames replayed per episode.")] = 40,
):
    """Rebuild the models from the file, replay sampled frames and check kinematics, loop gap and
    the equation of motion of the logged data."""
    from hybridmech.data import open_dataset
    from hybridmech.data.verify import verify as run_checks

    with open_dataset(data) as ds:
        with progress_bar("checksums", "channels") as on_progress:
            checked = ds.check_data(on_progress)  # every byte of /data against its CRC-32 (a one-line error if damaged)
        checks = run_checks(ds, episodes=episodes, frames=frames)
    if checked is not None:
        console.print(f"checksums: all {checked} (episode, channel) blocks of /data and the metadata match")
    t = Table("check", "worst", "limit", "unit", "", "note", title=f"verify {data}")
    for c in checks:
        mark = Text("pass", "green") if c.passed and not c.informational else ("info" if c.informational else Text("FAIL", "red"))
        t.add_row(c.name, f"{c.value:.3g}", "–" if c.informational else f"{c.limit:g}", c.unit, mark, c.note)
    console.print(t)
    failed = [c.name for c in checks if not c.passed]
    if failed:
        raise UserError(f"{data}: verification failed: {', '.join(failed)}")
    console.print("all checks passed")
