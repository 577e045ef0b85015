"""SIGTERM and SIGHUP as Ctrl-C: raised once, in the main thread only, and never where the signal was ignored."""

import os
import signal
import threading

import pytest

from csmc.termination import Terminated, exit_code, interrupt_on_termination


def test_the_first_signal_raises_and_a_second_during_the_cleanup_does_not():
    cleaned = False
    with pytest.raises(Terminated) as caught, interrupt_on_termination():
        try:
            os.kill(os.getpid(), signal.SIGTERM)
        finally:
            os.kill(os.getpid(), signal.SIGHUP)  # would cut this cleanup short if it raised too
            cleaned = True
    assert cleaned and caught.value.signum == signal.SIGTERM and exit_code(caught.value) == 143
    assert str(caught.value) == "SIGTERM" and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_a_signal_ignored_before_stays_ignored(monkeypatch):
    """nohup starts a program with SIGHUP ignored; taking it over ended `nohup csmc run` on the hangup."""
    monkeypatch.setattr(signal, "getsignal", lambda s: signal.SIG_IGN if s == signal.SIGHUP else signal.SIG_DFL)
    installed = {}
    real_signal = signal.signal
    monkeypatch.setattr(signal, "signal", lambda s, h: installed.setdefault(s, h) and real_signal(s, h))
    with interrupt_on_termination():
        pass
    assert signal.SIGHUP not in installed and signal.SIGTERM in installed


def test_outside_the_main_thread_nothing_is_installed():
    """Python runs handlers in the main thread only, and signal.signal() refuses any other."""
    failures = []

    def other() -> None:
        try:
            with interrupt_on_termination():
                pass
        except ValueError as exc:
            failures.append(exc)

    t = threading.Thread(target=other)
    t.start()
    t.join()
    assert failures == []
