"""The comm layer: delay in control ticks, drops, holding the last message, seeding."""

import pytest

from csmc.comm import Comm
from csmc.controllers.base import NeighbourMessage
from csmc.graph import build_topology
from csmc.types import Pose2D

Z = (0.0, 0.0, 0.0)


def _msgs(tick, n=3):
    return [NeighbourMessage(i, float(tick), Pose2D(), (0.0, 0.0), (0.0, 0.0), Z, 0.0, Z, Z) for i in range(n)]


def test_no_delay_delivers_this_tick_to_neighbours_only():
    comm = Comm(build_topology("chain", 3))
    inbox = comm.exchange(_msgs(0))
    assert set(inbox[0]) == {1} and set(inbox[1]) == {0, 2} and inbox[1][2].stamp == 0.0


def test_delay_in_ticks():
    comm = Comm(build_topology("complete", 3), delay_ticks=2)
    stamps = []
    for k in range(5):
        stamps.append(comm.exchange(_msgs(k))[0].get(1))
    assert stamps[0] is None and stamps[1] is None
    assert [m.stamp for m in stamps[2:]] == [0.0, 1.0, 2.0]


def test_per_link_delay_and_full_drop():
    delay = [[0, 1, 0], [0, 0, 0], [0, 0, 0]]
    drop = [[0, 0, 1], [0, 0, 0], [0, 0, 0]]
    comm = Comm(build_topology("complete", 3), delay_ticks=delay, drop_prob=drop)
    comm.exchange(_msgs(0))
    inbox = comm.exchange(_msgs(1))
    assert inbox[0][1].stamp == 0.0 and 2 not in inbox[0] and inbox[1][2].stamp == 1.0


def test_drops_hold_the_last_message_and_are_seeded():
    def run(seed):
        comm = Comm(build_topology("complete", 3), drop_prob=0.5, seed=seed)
        return [comm.exchange(_msgs(k))[0].get(1) for k in range(400)], comm

    seen, comm = run(3)
    assert 0.4 < comm.dropped / comm.sent < 0.6
    stamps = [m.stamp for m in seen if m is not None]
    assert stamps == sorted(stamps) and len(set(stamps)) < len(stamps)  # held messages repeat
    assert [m and m.stamp for m in run(3)[0]] == [m and m.stamp for m in seen]
    assert [m and m.stamp for m in run(4)[0]] != [m and m.stamp for m in seen]


@pytest.mark.parametrize(
    ("kw", "msg"),
    [
        ({"delay_ticks": -1}, "delay_ticks"),
        ({"delay_ticks": 0.5}, "whole"),
        ({"drop_prob": 1.5}, "drop_prob"),
        ({"delay_ticks": [[0, 1], [1, 0]]}, r"delay_ticks: expected a number or a finite 3 x 3 matrix"),
        ({"drop_prob": [0.1, 0.1, 0.1]}, r"drop_prob: expected a number or a finite 3 x 3 matrix"),
        ({"drop_prob": [[0, 0.1, 0], [0.1, 0], [0, 0, 0]]}, r"drop_prob: expected a number or a finite 3 x 3"),
    ],
)
def test_bad_comm_parameters(kw, msg):
    with pytest.raises(ValueError, match=msg):
        Comm(build_topology("complete", 3), **kw)


def test_a_drop_does_not_hold_up_a_delayed_message_already_on_its_way():
    """Delay is per message: the one sent at tick k arrives at tick k + 2 whether or not tick k + 2's is dropped."""
    comm = Comm(build_topology("complete", 3), delay_ticks=2, drop_prob=0.5, seed=1)
    held = [comm.exchange(_msgs(k))[0].get(1) for k in range(200)]
    delivered = {m.stamp for m in held if m is not None}  # each message that got through is held at its arrival
    assert 60 < len(delivered) < 140
    for k, m in enumerate(held):
        due = [s for s in delivered if s <= k - 2]
        assert (None if m is None else m.stamp) == (max(due) if due else None)


@pytest.mark.parametrize("delay", [0, 1])
def test_each_link_delivers_its_own_senders_message(delay):
    """Follower i's inbox holds under key j what j broadcast, never its own or another's."""
    comm = Comm(build_topology("complete", 3), delay_ticks=delay)
    for k in range(3):
        inbox = comm.exchange(_msgs(k))
    assert {(i, j): m.sender for i, box in enumerate(inbox) for j, m in box.items()} == {
        (i, j): j for i in range(3) for j in range(3) if i != j
    }


@pytest.mark.parametrize(
    ("kw", "msg"),
    [
        ({"drop_prob": float("nan")}, r"drop_prob: expected a number or a finite 3 x 3 matrix, got nan"),
        ({"delay_ticks": float("inf")}, r"delay_ticks: expected a number or a finite 3 x 3 matrix, got inf"),
        ({"drop_prob": -0.1}, r"drop_prob: expected probabilities in \[0, 1\], got -0.1"),
        ({"drop_prob": [[0, 1, 2], [0, 0, 0], [0, 0, 0]]}, r"in \[0, 1\], got \[\[0, 1, 2\]"),
        ({"delay_ticks": -1}, r"delay_ticks: expected whole numbers of control ticks >= 0, got -1"),
        ({"delay_ticks": 1.5}, r"whole numbers of control ticks >= 0, got 1.5"),
    ],
)
def test_bad_comm_parameters_are_named(kw, msg):
    with pytest.raises(ValueError, match=msg):
        Comm(build_topology("complete", 3), **kw)
