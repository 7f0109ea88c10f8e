"""``hybridmech model …``: inspect the mechanisms."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table
from rich.text import Text

from hybridmech.cli.common import Dof, Mjcf, MjcfAlias, Perturb, console, pick_mechanism
from hybridmech.core.errors import UserError

model_app = typer.Typer(no_args_is_help=True, rich_markup_mode=None, help="Inspect the mechanisms.")


def register(app: typer.Typer) -> None:
    app.add_typer(model_app, name="model")


@model_app.command("show")
def model_show(
    dof: Dof = None,
    model: Mjcf = None,
    model_alias: MjcfAlias = None,
    perturb: Perturb = None,
    xml: Annotated[Path | None, typer.Option("--xml", help="Write the compiled, perturbed MJCF here.")] = None,
    png: Annotated[Path | None, typer.Option("--png", help="Render the assembled mechanism to this PNG (headless).")] = None,
):
    """Joint table, link lengths, mobility and loop gap of a mechanism (after any perturbation)."""
    from hybridmech.sim.control import hold_and_excite
    from hybridmech.sim.mechanism import build, loop_gaps

    dof, model = pick_mechanism(dof, model, model_alias)
    for flag, out in (("--xml", xml), ("--png", png)):  # before any work: a bad path is a message, not a lost table
        if out is not None and (out.is_dir() or not out.parent.is_dir()):
            raise UserError(
                f"{flag} {out}: {'is a folder' if out.is_dir() else f'folder {out.parent} does not exist'}; give a file in an existing folder"
            )
    if png is not None and png.suffix.lower() != ".png":
        raise UserError(f"--png {png}: name the picture *.png")
    mech = build(dof=dof, path=model, perturbations=perturb or ())
    m = mech.model
    console.print(Text.assemble((str(mech.source), "bold"), f": {mech.info.title}"))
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
        from hybridmech.view.render import picture

        picture(mech, png)
        console.print(f"wrote {png}")
