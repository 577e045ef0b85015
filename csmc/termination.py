"""SIGTERM and SIGHUP end a command as Ctrl-C does: the robots stopped and disarmed, the run so far written.

kill, timeout(1), systemd stopping a unit and a dropped ssh session send them; left to Python's defaults they
ended the process at once, and an armed robot drove on its last setpoint until its watchdog latched TIMEOUT.
"""

from __future__ import annotations

import importlib
import os
import select
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import ModuleType

SIGNALS = (signal.SIGTERM, signal.SIGHUP)
HELD = (signal.SIGINT, *SIGNALS)


class Terminated(KeyboardInterrupt):
    """A termination signal, raised in the main thread wherever it was; the shell's code for it is 128 + signum."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@contextmanager
def interrupt_on_termination() -> Iterator[None]:
    """Within the block, the first SIGTERM or SIGHUP raises Terminated; the handlers before are restored after it.

    Only the first: a dropped ssh session sends SIGHUP more than once, and systemd SIGTERM then SIGHUP, and a
    second raise would cut short the stopping and the writing the first began. A signal ignored when the block
    began (nohup) stays ignored, one with a handler from C is left alone, and outside the main thread, where
    Python runs no handlers, nothing is changed.
    """
    raised = False

    def handler(signum: int, _frame: object) -> None:
        nonlocal raised
        if not raised:
            raised = True
            raise Terminated(signum)

    main = threading.current_thread() is threading.main_thread()
    ours = [s for s in SIGNALS if main and signal.getsignal(s) not in (signal.SIG_IGN, None)]
    previous = {s: signal.signal(s, handler) for s in ours}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


@contextmanager
def interrupts_held() -> Iterator[None]:
    """Within the block, SIGINT, SIGTERM and SIGHUP wait; the first is acted on as the block ends, as its handler
    before would have (Ctrl-C raises KeyboardInterrupt), unless the block ends in an interrupt already.

    For code that must not be cut short by one: trimesh's imports (under yourdfpy) catch BaseException, so a Ctrl-C
    there was swallowed and `fwbridge drive` went on to drive its pattern; open3d's turned it into an ImportError.
    Blocks nest; a signal ignored before stays ignored, and outside the main thread nothing changes.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held: list[int] = []
    previous = {s: h for s in HELD if (h := signal.getsignal(s)) not in (signal.SIG_IGN, None)}
    for s in previous:
        signal.signal(s, lambda signum, _frame: held.append(signum))
    interrupted = False
    try:
        yield
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        if held and not interrupted:
            first = held[0]
            handler = previous[first]
            if callable(handler):
                handler(first, None)
            else:  # SIG_DFL: the default action, which ends the process
                signal.raise_signal(first)


def import_held(name: str) -> ModuleType:
    """`import name` with interrupts held (interrupts_held): for libraries whose imports swallow or mangle them."""
    with interrupts_held():
        return importlib.import_module(name)


def exit_code(stop: BaseException) -> int:
    """128 + the signal for a termination (the interrupt itself or the cause of the runner's), else 130 (Ctrl-C)."""
    cause = stop if isinstance(stop, Terminated) else stop.__cause__
    return 128 + cause.signum if isinstance(cause, Terminated) else 130


def reader_gone() -> bool:
    """Whether stdout's reader left (`| head`: its pipe polls POLLERR); if so, the rest goes to devnull."""
    # only then is a BrokenPipeError no failure: one from a backend's socket must still be reported
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # replaced by a capture (pytest's), which has no pipe
        return False
    poller = select.poll()
    poller.register(fd, 0)
    if not any(events & select.POLLERR for _, events in poller.poll(0)):
        return False
    os.dup2(os.open(os.devnull, os.O_WRONLY), fd)
    return True
