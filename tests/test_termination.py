"""SIGTERM and SIGHUP as Ctrl-C: raised once, in the main thread only, and never where the signal was ignored."""

import os
import signal
import subprocess
import sys
import threading

import pytest

from csmc.termination import Terminated, exit_code, import_held, interrupt_on_termination, interrupts_held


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


# a module whose import catches BaseException around a Ctrl-C, as trimesh's does
EATS_CTRL_C = """import os, signal
try:
    os.kill(os.getpid(), signal.SIGINT)
    for _ in range(1000):
        pass
except BaseException:
    pass
"""


def _swallowed(signum: int) -> bool:
    """Send signum to this process inside a block that catches BaseException, as trimesh's imports do."""
    try:
        os.kill(os.getpid(), signum)
        for _ in range(1000):  # the handler runs between two bytecodes, soon after the kill
            pass
    except BaseException:
        return True
    return False


def test_a_held_interrupt_survives_a_block_that_catches_base_exception():
    assert _swallowed(signal.SIGINT), "without holding, the library eats the Ctrl-C"
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt), interrupts_held():
        assert not _swallowed(signal.SIGINT)
        reached = True
    assert reached, "the block ran to its end before the interrupt"
    assert signal.getsignal(signal.SIGINT) is before


def test_a_held_termination_raises_as_its_handler_would_and_an_ignored_signal_stays_ignored(monkeypatch):
    with pytest.raises(Terminated) as caught, interrupt_on_termination(), interrupts_held():
        assert not _swallowed(signal.SIGTERM)
    assert exit_code(caught.value) == 143
    real_getsignal = signal.getsignal
    monkeypatch.setattr(signal, "getsignal", lambda s: signal.SIG_IGN if s == signal.SIGHUP else real_getsignal(s))
    installed = []
    real_signal = signal.signal
    monkeypatch.setattr(signal, "signal", lambda s, h: installed.append(s) or real_signal(s, h))
    with interrupts_held():
        pass
    assert signal.SIGHUP not in installed and signal.SIGINT in installed


def test_a_block_already_interrupted_raises_once():
    with pytest.raises(KeyboardInterrupt) as caught, interrupts_held():
        os.kill(os.getpid(), signal.SIGINT)  # held
        raise KeyboardInterrupt("the first")
    assert str(caught.value) == "the first" and caught.value.__context__ is None


def test_a_module_whose_import_swallows_interrupts_is_imported_whole_then_interrupted(tmp_path, monkeypatch):
    (tmp_path / "eats_ctrl_c.py").write_text(EATS_CTRL_C + "WHOLE = True\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "eats_ctrl_c", raising=False)
    with pytest.raises(KeyboardInterrupt):
        import_held("eats_ctrl_c")
    assert sys.modules["eats_ctrl_c"].WHOLE


def test_the_robot_description_imports_yourdfpy_with_interrupts_held(tmp_path, monkeypatch):
    """trimesh, under yourdfpy, caught a Ctrl-C during its import, and `fwbridge drive` then drove its pattern."""
    from csmc import robot_description

    fake = tmp_path / "yourdfpy.py"
    fake.write_text(EATS_CTRL_C)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "yourdfpy", raising=False)  # restored after the test, if it was there
    try:
        with pytest.raises(KeyboardInterrupt):
            robot_description._load.__wrapped__(str(robot_description.default_urdf_path()), 0)
    finally:
        sys.modules.pop("yourdfpy", None)  # the fake


def test_the_handlers_before_the_block_are_put_back_after_it():
    """A handler the program had (not only SIG_DFL) is its handler again once the block has ended."""

    def mine(_signum: int, _frame: object) -> None:
        """A program's own handler, installed before the block."""

    before = {s: signal.signal(s, mine) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        with interrupt_on_termination():
            assert signal.getsignal(signal.SIGTERM) is not mine
        assert all(signal.getsignal(s) is mine for s in before)
    finally:
        for s, h in before.items():
            signal.signal(s, h)


def test_of_two_held_signals_the_first_is_acted_on():
    """A SIGTERM, then a SIGHUP while the block runs: the block ends in the SIGTERM, as its handler raises it."""
    with pytest.raises(Terminated) as caught, interrupt_on_termination(), interrupts_held():
        assert not _swallowed(signal.SIGTERM)
        assert not _swallowed(signal.SIGHUP)
    assert caught.value.signum == signal.SIGTERM


def test_an_interrupt_caused_by_a_termination_exits_with_its_signal():
    """The runner's interrupt is raised from the Terminated that stopped it: 128 + SIGHUP, not Ctrl-C's 130."""
    stop = KeyboardInterrupt("run interrupted")
    stop.__cause__ = Terminated(signal.SIGHUP)
    assert exit_code(stop) == 128 + signal.SIGHUP
    assert exit_code(KeyboardInterrupt()) == 130


def test_a_held_signal_with_its_default_action_ends_the_process_after_the_block():
    """SIG_DFL has no Python handler to call: the signal is raised again as the block ends, and ends the process."""
    program = (
        "import os, signal\n"
        "from csmc.termination import interrupts_held\n"
        "with interrupts_held():\n"
        "    os.kill(os.getpid(), signal.SIGTERM)\n"
        "    print('whole', flush=True)\n"
        "print('after the block')\n"
    )
    done = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, timeout=30)
    assert done.stdout == "whole\n" and done.returncode == -signal.SIGTERM


def test_outside_the_main_thread_holding_changes_nothing():
    """interrupts_held in another thread runs its block and installs nothing (signal.signal() would refuse)."""
    ran, failures = [], []

    def other() -> None:
        try:
            with interrupts_held():
                ran.append(True)
        except ValueError as exc:
            failures.append(exc)

    t = threading.Thread(target=other)
    t.start()
    t.join()
    assert ran == [True] and failures == []
