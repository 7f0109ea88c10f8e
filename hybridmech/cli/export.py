"""``hybridmech pack | export``: a compact copy of a dataset, and its episodes in the formats the
field shares (Minari, LeRobot v3)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import typer

from hybridmech.cli.common import console, progress_bar

Data = Annotated[Path, typer.Argument(metavar="DATA", help="A dataset written by hybridmech gen.")]
Compression = Literal["gzip", "lzf", "none"]
Format = Literal["minari", "lerobot"]


def register(app: typer.Typer) -> None:
    app.command("pack")(pack)
    app.command("export")(export)


def pack(
    data: Data,
    out: Annotated[Path | None, typer.Option("--out", help="Packed file to write (default: replace DATA once the packed copy is complete).")] = None,
    compression: Annotated[
        Compression,
        typer.Option("--compression", help="gzip (deflate: every HDF5 tool reads it), lzf (faster; other HDF5 tools need a plugin) or none."),
    ] = "gzip",
    level: Annotated[int | None, typer.Option("--level", help="gzip level 0–9 (default 4).")] = None,
):
    """Rewrite a finished dataset with chunked, compressed /data (same values, same checksums)."""
    _pack(data, out, compression, level, echo=True)


def _pack(data: Path, out: Path | None, compression: str, level: int | None, echo: bool) -> dict:
    """Pack with progress on stderr; the result's line on stdout where ``echo``; returns the result."""
    from hybridmech.data.pack import pack as run_pack

    with progress_bar("pack", "channels") as on_progress:
        result = run_pack(data, out, compression=compression, level=level, on_progress=on_progress)
    if echo:
        console.print(
            f"packed {data} → {result.path}: {result.bytes_before / 1e6:.1f} MB → {result.bytes_after / 1e6:.1f} MB ({result.ratio:.2f}× smaller, {result.compression})",
            soft_wrap=True,
        )
    keys = ("bytes_before", "bytes_after", "ratio", "compression")
    return {"path": str(result.path), "already_packed": False, **{k: getattr(result, k) for k in keys}}


def pack_after_gen(out: Path, echo: bool = True) -> dict:
    """``gen --pack``: pack the finished file in place, unless it is packed already; returns what
    ``gen --json`` reports of it (its line on stdout where ``echo``)."""
    from hybridmech.data.pack import is_packed

    if is_packed(out):
        if echo:
            console.print(f"{out} is packed already")
        return {"path": str(out), "already_packed": True}
    return _pack(out, None, "gzip", None, echo)


def export(
    data: Data,
    to: Annotated[Format, typer.Option("--to", help="minari (Farama's offline-RL datasets) or lerobot (LeRobot dataset v3.0 layout).")],
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="lerobot: the dataset folder (default: DATA's name without .h5, -SPLIT appended unless --split all); minari: the datasets root (default: MINARI_DATASETS_PATH or ~/.minari/datasets).",
        ),
    ] = None,
    name: Annotated[
        str | None,
        typer.Option("--name", help="Dataset id (minari: namespace/name-vN, default hybridmech/STEM-v0 or STEM-SPLIT-v0; lerobot: repo id)."),
    ] = None,
    fps: Annotated[float, typer.Option("--fps", help="Frame rate of the export: the 1 kHz log is decimated to it (a divisor of 1000).")] = 100.0,
    split: Annotated[
        str,
        typer.Option(
            "--split",
            metavar="SPLIT",
            help="Episodes to export: train, val, test, ood (the --holdout-config configurations), config:K or all. "
            "Train on a --split train export: LeRobot and Minari read every episode of a dataset.",
        ),
    ] = "all",
    holdout_config: Annotated[
        list[int] | None,
        typer.Option("--holdout-config", metavar="K", help="Configuration K is held out: out of train/val/test, the ood split. Repeatable."),
    ] = None,
    license: Annotated[
        str, typer.Option("--license", metavar="LICENSE", help="lerobot: the dataset card's license (a Hub identifier).")
    ] = "apache-2.0",
    author: Annotated[str, typer.Option("--author", metavar="NAME", help="minari: the dataset's author.")] = "hybridmech",
    author_email: Annotated[
        str | None, typer.Option("--author-email", metavar="CONTACT", help="minari: the author's e-mail or other contact.")
    ] = None,
    code_permalink: Annotated[
        str | None,
        typer.Option(
            "--code-permalink", metavar="URL", help="minari: a link to the code that made the data (default: the hybridmech release and gen command)."
        ),
    ] = None,
):
    """Export the episodes of a split (measured state, commands, environment state, exact channels, configuration, split) to Minari or LeRobot."""
    from hybridmech.export import export as run_export

    with progress_bar("export", "episodes") as on_progress:
        result = run_export(
            data,
            to,
            out=out,
            name=name,
            fps=fps,
            split=split,
            holdout_configs=holdout_config or [],
            license=license,
            author=author,
            author_email=author_email,
            code_permalink=code_permalink,
            on_progress=on_progress,
        )
    console.print(
        f"exported {result.episodes} episodes ({result.frames:,} frames at {result.fps:g} fps, split {split}) of {data} to {result.format} {result.name} at {result.path}",
        soft_wrap=True,
    )
