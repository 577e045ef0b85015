"""SIGTERM and SIGHUP end a command as Ctrl-C does: the robots stopped and disarmed, the run so far written.

kill, timeout(1), systemd stopping a unit and a dropped ssh session send them; left to Python's defaults they
ended the process at once, and an armed robot drove on its last setpoint until its watchdog latched TIMEOUT.
"""

from __future__ import annotations

import signal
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
    """Within the block, SIGTERM and SIGHUP raise Terminated; the handlers before are restored after it."""

    def handler(signum: int, _frame: object) -> None:
        raise Terminated(signum)

    previous = {s: signal.signal(s, handler) for s in SIGNALS}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def exit_code(stop: BaseException) -> int:
    """128 + the signal for a termination (the interrupt itself or the cause of the runner's), else 130 (Ctrl-C)."""
    cause = stop if isinstance(stop, Terminated) else stop.__cause__
    return 128 + cause.signum if isinstance(cause, Terminated) else 130
