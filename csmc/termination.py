"""SIGTERM and SIGHUP end a command as Ctrl-C does: the robots stopped and disarmed, the run so far written.

kill, timeout(1), systemd stopping a unit and a dropped ssh session send them; left to Python's defaults they
ended the process at once, and an armed robot drove on its last setpoint until its watchdog latched TIMEOUT.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

SIGNALS = (signal.SIGTERM, signal.SIGHUP)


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


def exit_code(stop: BaseException) -> int:
    """128 + the signal for a termination (the interrupt itself or the cause of the runner's), else 130 (Ctrl-C)."""
    cause = stop if isinstance(stop, Terminated) else stop.__cause__
    return 128 + cause.signum if isinstance(cause, Terminated) else 130
