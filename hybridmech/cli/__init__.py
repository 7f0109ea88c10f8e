"""The ``hybridmech`` command line: a thin typer layer over the package.

Every user mistake is a ``UserError``, caught once in ``main`` and turned into one line on
stderr and exit code 2 (an interrupt: 130 for SIGINT, 143 for SIGTERM); ``--debug`` prints the
traceback above that line and keeps the exit code, so a script sees the same code either way.
Each command group lives in its own module of this package; only this package imports typer.
"""

from __future__ import annotations

import sys
from typing import Annotated

import typer

from hybridmech import __version__
from hybridmech.cli.common import FLAGS, console
from hybridmech.core.errors import UserError

app = typer.Typer(
    no_args_is_help=True,
    add_completion=True,  # --install-completion / --show-completion for bash, zsh, fish, PowerShell
    rich_markup_mode=None,  # plain help: brackets print as written (hybridmech[cluster]), flags show no <bool>
    pretty_exceptions_enable=False,
    help="hybridmech: data of hybrid mechanisms, and a bench for their trajectory predictors.",
)

_state = {"debug": False}  # the root's --debug, for main's error handling


def _version(value: bool):
    if value:
        import mujoco

        console.print(f"hybridmech {__version__} (mujoco {mujoco.__version__})")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")] = False,
    debug: Annotated[bool, typer.Option("--debug", help="Print the traceback above an error's one-line message (same exit code).")] = False,
):
    """hybridmech: data of hybrid mechanisms, and a bench for their trajectory predictors."""
    _state["debug"] = debug  # as parsed: "--debug" given as a value (a path, a name) is no flag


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
__import__("hybridmech.cli.export", fromlist=["register"]).register(app)  # pack, export
__import__("hybridmech.cli.help", fromlist=["use_for"]).use_for(app)  # DATA..., PATH: no {DATA} or <list[Path]> in any help


def main() -> None:
    from hybridmech.core import interrupt

    # SIGINT and SIGTERM: exit 130 and 143 with one line, never swallowed on the way (core.interrupt)
    with interrupt.installed():
        _main(interrupt)


def _main(interrupt) -> None:
    try:  # typer vendors click: its exceptions live in typer._click (older typer: in click)
        from typer._click.exceptions import ClickException, NoArgsIsHelpError
    except ImportError:  # pragma: no cover
        from click.exceptions import ClickException, NoArgsIsHelpError
    from typer import Abort

    _state["debug"] = False  # set by _root once the root options are parsed (main can run twice in one process)
    try:
        # standalone_mode=False: usage errors come here as exceptions, so they get the same
        # one-line form as every other error instead of typer's boxed panel
        code = app(standalone_mode=False)
    except UserError as exc:
        if interrupt.received():  # an error on the way out of an interrupted command: the interrupt is the news
            _fail(_interrupted(), interrupt.exit_code(exc))
        _fail(exc.for_cli(FLAGS), 2)
    except NoArgsIsHelpError:
        sys.exit(2)  # the help has been printed
    except ClickException as exc:  # unknown command or option, a value of the wrong type, …
        ctx = getattr(exc, "ctx", None)
        _state["debug"] = False  # a typing mistake: typer's own frames tell nothing
        _fail(_usage_message(exc) + (f" (see {ctx.command_path} --help)" if ctx is not None else ""), exc.exit_code)
    except (KeyboardInterrupt, Abort) as exc:  # Ctrl-C, SIGTERM (interrupt.Terminated)
        _fail(_interrupted(), interrupt.exit_code(exc))
    except SystemExit as exc:
        if exc.code == 15:  # Ray's driver replaces the SIGTERM handler with sys.exit(SIGTERM)
            _fail(_interrupted(), 143)
        raise
    except Exception as exc:
        if _caused_by_interrupt(exc) or interrupt.received():  # a library that turned Ctrl-C into an error of its own
            _fail(_interrupted(), interrupt.exit_code(exc))
        if not isinstance(exc, OSError):  # a bug: its traceback, exit 1 (with or without --debug)
            raise
        if _no_space(exc):
            _fail(f"no space left on device{f' writing {exc.filename}' if exc.filename else ''}; free some space and rerun the same command", 2)
        # a file-system error on a path the user gave (a folder that does not exist or is read-only,
        # a name too long, a file where a folder should be): one line naming the path and the reason
        where = f"{exc.filename}: " if exc.filename else ""
        _fail(f"{where}{exc.strerror or exc}; check the path (it must be writable where output goes) and rerun", 2)
    if code == 130 or interrupt.received():  # typer turns Ctrl-C (KeyboardInterrupt) into exit code 130
        _fail(_interrupted(), interrupt.exit_code())
    from hybridmech.cli.common import NOTICES, err_console

    for notice in dict.fromkeys(NOTICES) if code in (0, None) else ():
        err_console.print(notice, soft_wrap=True, highlight=False, markup=False)
    sys.exit(code if isinstance(code, int) else 0)


def _usage_message(exc) -> str:
    """typer's message, with a value outside an enumerated flag's choices said as the library
    says it: "unknown model 'gpt' (--model); choose one of: …"."""
    import re

    text = exc.format_message().replace("Value error, ", "")
    param = getattr(exc, "param", None)
    desc = getattr(param, "type_descriptor", None)
    bad = re.search(r"'([^']*)' is not one of", text)
    if bad is None or desc is None or not desc.is_choice:
        return text
    flag = max(param.opts, key=len) if param.opts else param.name
    noun = _CHOICE_NOUNS.get(param.name, param.name.replace("_", " "))
    return f"unknown {noun} {bad.group(1)!r} ({flag}); choose one of: {', '.join(map(str, desc.choices))}"


_CHOICE_NOUNS = {"to": "export format"}  # flags whose name is no noun ("unknown to 'parquet'" says nothing)


def _caused_by_interrupt(exc: BaseException) -> bool:
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def _interrupted() -> str:
    command = next((a for a in sys.argv[1:] if not a.startswith("-")), "")
    if command == "train":
        return "interrupted; the run keeps its last checkpoint: add --resume to the same command to continue"
    if command == "gen":
        return "interrupted; rerun the same command to resume"
    return "interrupted"


def _fail(message: str, code: int) -> None:
    """One line on stderr (whatever the message holds), then exit ``code``; with ``--debug`` the
    traceback of the exception being handled comes first."""
    if _state["debug"] and sys.exc_info()[1] is not None:
        import traceback

        traceback.print_exc()
    print("hybridmech: error: " + "; ".join(line.strip() for line in str(message).splitlines() if line.strip()), file=sys.stderr)
    sys.exit(code)


def _no_space(exc: OSError) -> bool:
    import errno

    text = str(exc)
    return exc.errno in (errno.ENOSPC, errno.EDQUOT) or "No space left" in text or "errno = 28," in text
