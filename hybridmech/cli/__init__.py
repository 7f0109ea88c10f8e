"""The ``hybridmech`` command line: a thin typer layer over the package.

Every user mistake is a ``UserError``, caught once in ``main`` and turned into one line on
stderr and exit code 2; ``--debug`` shows the traceback instead. Each command group lives in
its own module of this package; only this package imports typer.
"""

from __future__ import annotations

import sys
from typing import Annotated

import typer

from hybridmech import __version__
from hybridmech.cli.common import console
from hybridmech.errors import UserError

app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False, help="hybridmech: data of hybrid mechanisms, and a bench for their trajectory predictors.")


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


from hybridmech.cli import bench as _bench  # noqa: E402  (command modules register on app)
from hybridmech.cli import data as _data  # noqa: E402
from hybridmech.cli import learn as _learn  # noqa: E402
from hybridmech.cli import model as _model  # noqa: E402, F401
from hybridmech.cli import view as _view  # noqa: E402

_bench.register(app)
_data.register(app)
_model.register(app)
_learn.register(app)
_view.register(app)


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
        print("hybridmech: interrupted; rerun the same command to resume", file=sys.stderr)
        sys.exit(130)
