"""The ``hybridmech`` command line: a thin typer layer over the package.

Every user mistake is a ``UserError``, caught once in ``main`` and turned into one line on
stderr and exit code 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from hybridmech import __version__
from hybridmech.errors import UserError

app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False, help=__doc__.splitlines()[0])
model_app = typer.Typer(no_args_is_help=True, help="Inspect the mechanisms.")
app.add_typer(model_app, name="model")
console = Console(width=max(100, Console().width))

Dof = Annotated[int | None, typer.Option("--dof", help="Built-in mechanism with N joints (6–10).")]
ModelPath = Annotated[Path | None, typer.Option("--model", help="Your own MJCF (hinge/slide joints) instead of --dof.")]
Perturb = Annotated[
    list[str] | None,
    typer.Option("--perturb", "-p", help="Structural edit, e.g. link:coupler=1.05, range:elbow_p=0.5, payload=0.5, or a TOML file. Repeatable."),
]


def _version(value: bool):
    if value:
        import mujoco

        console.print(f"hybridmech {__version__} (mujoco {mujoco.__version__})")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")] = False,
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks instead of one-line errors.")] = False,
):
    """hybridmech: data of hybrid mechanisms, and a bench for their trajectory predictors."""


def _mechanism(dof, model, perturb):
    from hybridmech.mechanism import build

    if dof is None and model is None:
        dof = 6
    return build(dof=dof, path=model, perturbations=perturb or ())


@model_app.command("show")
def model_show(
    dof: Dof = None,
    model: ModelPath = None,
    perturb: Perturb = None,
    xml: Annotated[Path | None, typer.Option("--xml", help="Write the compiled, perturbed MJCF here.")] = None,
    png: Annotated[Path | None, typer.Option("--png", help="Render the assembled mechanism to this PNG (headless).")] = None,
):
    """Joint table, link lengths, mobility and loop gap of a mechanism (after any perturbation)."""
    from hybridmech.control import hold_and_excite
    from hybridmech.mechanism import loop_gaps

    mech = _mechanism(dof, model, perturb)
    m = mech.model
    console.print(f"[bold]{mech.source}[/]: {mech.info.title}")
    if mech.perturbations:
        console.print("perturbed: " + ", ".join(map(str, mech.perturbations)))
    joints = Table("joint", "type", "role", "loop", "range", "home", title="joints (the J axis, in this order)")
    for j in mech.joints:
        rng = "unlimited" if j.range is None else f"[{j.range[0]:+.3f}, {j.range[1]:+.3f}]"
        joints.add_row(j.name, j.kind, "actuated" if j.actuated else "passive", j.loop or "–", rng, f"{mech.home[j.dof]:+.4f}")
    console.print(joints)
    if mech.info.links:
        links = Table("link", "body", "length [m]", "what it is", title="links")
        for link in mech.info.links:
            links.add_row(link.name, link.body, f"{mech.link_lengths()[link.name]:.4f}", link.description)
        console.print(links)
    data = mech.new_data()
    gap = loop_gaps(m, data)
    held = hold_and_excite(mech, seconds=0.5)
    console.print(f"mobility: {mech.mobility} (joints {m.njnt}, loops {len(mech.loops)}: {', '.join(mech.loops) or 'none'})")
    if len(gap):
        console.print(f"loop gap: {gap.max():.2e} m assembled, {held.max() * 1e6:.2f} µm held 0.5 s under gravity")
    console.print(f"configuration id: {mech.config_id}")
    if xml:
        try:
            xml.write_text(mech.xml)
        except OSError as exc:
            raise UserError(f"{xml}: cannot write: {exc.strerror}") from None
        console.print(f"wrote {xml}")
    if png:
        from hybridmech.render import picture

        picture(mech, png)
        console.print(f"wrote {png}")


def main() -> None:
    debug = "--debug" in sys.argv[1:]
    try:
        app()
    except UserError as exc:
        if debug:
            raise
        print(f"hybridmech: error: {exc}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("hybridmech: interrupted", file=sys.stderr)
        sys.exit(130)
