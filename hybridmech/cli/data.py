"""``hybridmech gen | info | verify``: make datasets and look inside them."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table
from rich.text import Text

from hybridmech.cli.common import (
    Backend,
    Dof,
    JsonFlag,
    Mjcf,
    MjcfAlias,
    ProgressLines,
    complete_shipped,
    console,
    err_console,
    pick_mechanism,
    print_json,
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
    model: Mjcf = None,
    model_alias: MjcfAlias = None,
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
    as_json: JsonFlag = False,
):
    """Simulate episodes under the 1 kHz fieldbus loop and write one HDF5 dataset (resumable)."""
    from hybridmech.gen import generate
    from hybridmech.sim import scenario as scenarios
    from hybridmech.sim.native import fieldbus

    dof, model = pick_mechanism(dof, model, model_alias)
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
    result = _gen_result(summary, sc, out)
    if not as_json:
        _print_gen(result)
    if pack:  # in --json, the pack's result goes into the summary instead of a line of its own
        from hybridmech.cli.export import pack_after_gen

        result["packed"] = pack_after_gen(out, echo=not as_json)
    if as_json:
        print_json(result)


def _gen_result(summary, sc, out: Path) -> dict:
    """gen's closing summary as plain data (``--json`` prints it, the table shows it)."""
    from hybridmech.data import open_dataset

    with open_dataset(summary.out) as ds:
        empty = [k for k, n in enumerate(ds.episodes_per_config()) if n == 0]
    return {
        "out": str(out),
        "already_complete": summary.already_complete,
        "episodes": summary.episodes,
        "diverged": summary.diverged,
        "configurations": summary.configurations,
        "configurations_without_episodes": empty,
        "frames": summary.frames,
        "rate_hz": 1 / sc.fieldbus.cycle_s,
        "motion_s": summary.frames * sc.fieldbus.cycle_s,
        "sim_steps": summary.sim_steps,
        "sim_steps_per_s": summary.steps_per_second,
        "seconds": summary.seconds,
        "resumed_chunks": summary.resumed_chunks,
        "bytes": summary.bytes,
        "packed": None,
    }


def _print_gen(r: dict) -> None:
    if r["already_complete"]:
        console.print(f"{r['out']} is already complete (same scenario, seed and model): nothing to do")
        return
    table = Table(title=f"generated {r['out']}", show_header=False)
    for key, value in (
        ("episodes", f"{r['episodes']} written, {r['diverged']} diverged/rejected"),
        ("configurations", _configurations(r)),
        ("frames", f"{r['frames']:,} at {r['rate_hz']:g} Hz ({r['motion_s']:.0f} s of motion)"),
        (
            "throughput",
            f"{r['sim_steps_per_s'] / 1e3:.0f}k sim-steps/s over {r['seconds']:.1f} s"
            + (f" (resumed {r['resumed_chunks']} chunks)" if r["resumed_chunks"] else ""),
        ),
        ("file", f"{r['bytes'] / 1e6:.1f} MB at {r['out']}"),
    ):
        table.add_row(key, value)
    console.print(table)


def _configurations(r: dict) -> str:
    """The summary's configurations row: their number, and any that got no episode."""
    empty = r["configurations_without_episodes"]
    if not empty:
        return str(r["configurations"])
    why = (
        f"episodes go to the configurations in turn: give --episodes ≥ {r['configurations']}"
        if r["episodes"] + r["diverged"] < r["configurations"]
        else "its episodes diverged"
    )
    return f"{r['configurations']}; configuration {', '.join(map(str, empty))} got no episode ({why})"


def info(data: Data, as_json: JsonFlag = False):
    """Schema, composition and statistics of a dataset (the paper's Tables 1 and 3)."""
    from hybridmech.data import open_dataset
    from hybridmech.data.summary import describe

    with open_dataset(data) as ds:
        d = describe(ds)
    if as_json:
        print_json(d)
        return
    v = d["versions"]
    console.print(Text.assemble((str(data), "bold"), f": {d['mechanism']} — {d['title']}"))
    console.print(f"format {d['format']} v{d['format_version']}, hybridmech {v['hybridmech']}, MuJoCo {v['mujoco']}, numpy {v['numpy']}")
    console.print(f"joints (J={len(d['joints'])}): " + ", ".join(f"{j['name']}{'' if j['actuated'] else ' (passive)'}" for j in d["joints"]))
    _composition(d)
    _modal_stats(d)
    schema = Table("channel", "shape", "unit", "meaning", title="schema (per frame)")
    for c in d["schema"]:
        schema.add_row(c["name"], "×".join(map(str, c["shape"])) or "scalar", c["unit"], c["description"])
    console.print(schema)


def _composition(d: dict) -> None:
    c = d["composition"]
    w = c["window"]
    t = Table(
        "split", "episodes", "frames", f"windows (T_in={w['input_frames']}, H={w['horizon']} at {w['rate_hz']:g} Hz)", "configurations", "joints",
        title="composition (Table 3)",
    )  # fmt: skip
    for name in ("train", "val", "test"):
        s = c[name]
        t.add_row(name, str(s["episodes"]), f"{s['frames']:,}", f"{s['windows']:,}", str(s["configurations"]), str(len(d["joints"])))
    console.print(t)
    configs = Table(
        "config", "id", "perturbation", "episodes", title=f"structural configurations ({d['diverged']} episodes diverged and were not written)"
    )
    for k in d["configurations"]:
        configs.add_row(str(k["index"]), k["id"], ", ".join(k["perturbations"]) or "nominal", str(k["episodes"]))
    console.print(configs)


def _modal_stats(d: dict) -> None:
    t = Table("modality", "unit", "mean", "std", "max", "min", "mean |x|", title="measured signals of the actuated joints (Table 1)")
    for s in d["signals"]:
        t.add_row(s["label"], s["unit"], *(f"{s[k]:.2f}" for k in ("mean", "std", "max", "min", "mean_abs")))
    console.print(t)
    per_joint = Table(
        "joint", "angle mean ± std [deg]", "velocity std [deg/s]", "torque mean ± std [N·m]", title="per joint (exact statistics over all frames)"
    )
    for j in d["per_joint"]:
        per_joint.add_row(
            j["joint"],
            f"{j['angle_mean_deg']:+.2f} ± {j['angle_std_deg']:.2f}",
            f"{j['velocity_std_deg_s']:.2f}",
            f"{j['torque_mean_nm']:+.3f} ± {j['torque_std_nm']:.3f}",
        )
    console.print(per_joint)


def verify(
    data: Data,
    episodes: Annotated[int, typer.Option("--episodes", help="Episodes to replay.")] = 8,
    frames: Annotated[int, typer.Option("--frames", help="Frames replayed per episode.")] = 40,
    as_json: JsonFlag = False,
):
    """Rebuild the models from the file, replay sampled frames and check kinematics, loop gap and
    the equation of motion of the logged data."""
    from hybridmech.data import open_dataset
    from hybridmech.data.verify import verify as run_checks

    with open_dataset(data) as ds:
        with progress_bar("checksums", "channels") as on_progress:
            checked = ds.check_data(on_progress)  # every byte of /data against its CRC-32 (a one-line error if damaged)
        with progress_bar("verify", "episodes") as on_progress:
            checks = run_checks(ds, episodes=episodes, frames=frames, on_progress=on_progress)
    failed = [c.name for c in checks if not c.passed]
    if as_json:  # printed before a failure's one-line error: a script gets the worst values either way
        rows = [{**dataclasses.asdict(c), "passed": c.passed} for c in checks]
        print_json({"file": str(data), "checksums": checked, "checks": rows, "passed": not failed})
    else:
        _print_checks(data, checked, checks)
    if failed:
        raise UserError(f"{data}: verification failed: {', '.join(failed)}")
    if not as_json:
        console.print("all checks passed")


def _print_checks(data: Path, checked: int | None, checks) -> None:
    if checked is not None:
        console.print(f"checksums: all {checked} (episode, channel) blocks of /data and the metadata match")
    t = Table("check", "worst", "limit", "unit", "", "note", title=f"verify {data}")
    for c in checks:
        mark = Text("pass", "green") if c.passed and not c.informational else ("info" if c.informational else Text("FAIL", "red"))
        t.add_row(c.name, f"{c.value:.3g}", "–" if c.informational else f"{c.limit:g}", c.unit, mark, c.note)
    console.print(t)
