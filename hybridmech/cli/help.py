"""Help that shows what a user types: ``DATA`` and ``DATA...`` in the usage line (typer writes a
required argument as ``{DATA}``), and value names (``INTEGER``, ``FLOAT``, ``TEXT``, ``PATH``)
where typer shows Python types (``<int>``, ``<list[Path]>``). Enumerated flags keep their choices
(``<local|ray>``): those are what a user may type."""

from __future__ import annotations

from pathlib import Path
from typing import get_args

import typer
from typer.core import TyperCommand

METAVARS = {int: "INTEGER", float: "FLOAT", str: "TEXT", Path: "PATH"}


class Command(TyperCommand):
    """A typer command whose help names values instead of their Python types."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        for param in self.params:
            if param.param_type_name == "option" and param.metavar is None and not getattr(param, "is_flag", False):
                param.metavar = _metavar(param)

    def collect_usage_pieces(self, ctx) -> list[str]:
        pieces = [self.options_metavar] if self.options_metavar else []
        for param in self.get_params(ctx):
            if param.param_type_name == "argument":
                name = _argument_name(param)
                pieces.append(name if param.required else f"[{name}]")
        return pieces

    def format_options(self, ctx, formatter) -> None:
        rows = {"argument": [], "option": []}
        for param in self.get_params(ctx):
            record = param.get_help_record(ctx)
            if record is None or param.param_type_name not in rows:
                continue
            if param.param_type_name == "argument":  # its name alone, without typer's "<path>"
                record = (_argument_name(param), record[1])
            rows[param.param_type_name].append(record)
        for title, key in (("Arguments", "argument"), ("Options", "option")):
            if rows[key]:
                with formatter.section(title):
                    formatter.write_dl(rows[key])


def _argument_name(param) -> str:
    name = param.metavar or param.name.upper()
    return name + ("..." if param.nargs != 1 else "")


def _metavar(param) -> str | None:
    """The value name of an option, or None where typer's own display says more (choices) or
    the type is not one of ``METAVARS``; a list option (repeatable) names one value."""
    desc = getattr(param, "type_descriptor", None)
    if desc is None or desc.is_choice:  # an older typer (click's own names), or choices
        return None
    if desc.is_path:
        return METAVARS[Path]
    annotation = desc.annotation
    if desc.is_list and get_args(annotation):
        annotation = get_args(annotation)[0]
    return METAVARS.get(annotation)


def use_for(app: typer.Typer) -> None:
    """Give every command of ``app`` (and of its sub-apps) this help, where it names no class of
    its own (typer fills in its plain ``TyperCommand``)."""
    for info in app.registered_commands:
        if info.cls in (None, TyperCommand):
            info.cls = Command
    for group in app.registered_groups:
        use_for(group.typer_instance)
