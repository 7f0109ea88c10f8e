"""Clean interrupts: Ctrl-C (SIGINT) and SIGTERM end a command the same way, and neither can be
swallowed on its way.

``installed()`` (the CLI's ``main`` runs every command inside it) gives both signals a Python
handler in this process: SIGINT raises ``KeyboardInterrupt`` as Python's own does, SIGTERM
raises ``Terminated``, a ``KeyboardInterrupt`` too, so every clean-up written for Ctrl-C runs for
it as well; the CLI turns them into exit 130 and 143. A child that forked from this process
(a pool worker) keeps the default behaviour of each signal.

Python runs a signal handler at the next bytecode of the main thread, wherever that is: inside
a ``__del__`` or a weakref callback (the HDF5 bindings drop their objects' ids through one), the
exception is "ignored" (printed, then dropped) and the command would go on as if nothing had
happened. So the interrupt is remembered (``received``), an interrupt that ends up "ignored" is
delivered again at once (``sys.unraisablehook``), and every step that publishes an output (a
rename into place) calls ``check()`` first, which raises for any interrupt received so far.

``held()`` defers both signals over a few lines that must not be split (moving a finished
output's files into place); an interrupt that arrived meanwhile is raised at the end.
"""

from __future__ import annotations

import _thread
import contextlib
import os
import signal
import sys
import threading

CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}

_state = {"pid": None, "received": None, "holding": None, "token": None, "raised": False}


class Terminated(KeyboardInterrupt):
    """SIGTERM: the command was asked to stop (by ``kill``, a scheduler, a container runtime)."""


def _raise_for(signum: int):
    _state["raised"] = True
    if signum == signal.SIGTERM:
        raise Terminated("terminated (SIGTERM)")
    raise KeyboardInterrupt


def _handler(signum, frame):
    if os.getpid() != _state["pid"]:  # a forked child: the signal's default behaviour
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)
        return
    if _state["received"] is None or signum == signal.SIGTERM:
        _state["received"] = signum
    if _state["holding"] is not None:
        _state["holding"].append(signum)
        return
    _raise_for(signum)


def _unraisable(hook):
    def unraisable(info):
        exc = info.exc_value
        if not (isinstance(exc, KeyboardInterrupt) and os.getpid() == _state["pid"]):
            hook(info)
            return
        # raised where Python cannot propagate it (a __del__, a weakref callback): deliver it again
        # from another thread, so that it arrives once this callback has returned (a bare thread:
        # threading's would wait for its start here, and gen forks its workers only where none runs)
        _state["raised"] = False  # dropped: not raised after all
        try:
            _thread.start_new_thread(_again, (_signal_of(exc), _state["token"]))
        except KeyboardInterrupt as early:  # it came back before this hook returned: once more
            with contextlib.suppress(KeyboardInterrupt):
                _thread.start_new_thread(_again, (_signal_of(early), _state["token"]))

    return unraisable


def _signal_of(exc: BaseException) -> int:
    return signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT


def _again(signum: int, token: object) -> None:
    # not once the command is over (the caller's handlers are back), nor when check() raised it meanwhile
    if _state["token"] is token and not _state["raised"]:
        _thread.interrupt_main(signum)


@contextlib.contextmanager
def installed():
    """Run the block with the handlers, the unraisable hook and a fresh ``received``; the
    previous ones are back afterwards (the CLI can run in a caller's process, e.g. a test)."""
    if threading.current_thread() is not threading.main_thread():  # pragma: no cover
        yield
        return
    before = {s: signal.getsignal(s) for s in CODES}
    hook, state = sys.unraisablehook, dict(_state)
    _state.update(pid=os.getpid(), received=None, holding=None, token=object(), raised=False)
    for s in CODES:
        if before[s] is not signal.SIG_IGN:  # nohup, a background job: an ignored SIGINT stays ignored
            signal.signal(s, _handler)
    sys.unraisablehook = _unraisable(hook)
    try:
        yield
    finally:
        for s, previous in before.items():
            signal.signal(s, previous if previous is not None else signal.SIG_DFL)
        sys.unraisablehook = hook
        _state.update(state)


def received() -> int | None:
    """The signal (SIGINT or SIGTERM, SIGTERM when both) received since ``installed``, or None."""
    return _state["received"]


def exit_code(exc: BaseException | None = None) -> int:
    """143 for a SIGTERM (received, or ``exc`` caused by a ``Terminated``), else 130."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, Terminated):
            return CODES[signal.SIGTERM]
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return CODES.get(_state["received"], 130)


def check() -> None:
    """Raise for an interrupt received so far (call it before publishing an output)."""
    if _state["received"] is not None and _state["pid"] == os.getpid():
        _raise_for(_state["received"])


@contextlib.contextmanager
def held():
    """Defer SIGINT and SIGTERM over the block (a few renames); raise the first that came at its
    end. Nested or outside ``installed()``, the block runs as it is."""
    if _state["holding"] is not None or _state["pid"] != os.getpid() or threading.current_thread() is not threading.main_thread():
        yield
        return
    _state["holding"] = []
    try:
        yield
    finally:
        came, _state["holding"] = _state["holding"], None
    if came:
        _raise_for(signal.SIGTERM if signal.SIGTERM in came else came[0])
