"""The virtual leader's path follower: a path it can follow, or a clear refusal."""

import pytest

from csmc.leader import PathLeader
from csmc.types import Pose2D


@pytest.mark.parametrize("path", [[(1.0, 2.0), (1.0, 2.0)], [(1.0, 2.0), (1.0, 2.0 + 1e-12), (1.0, 2.0)]])
def test_a_path_that_collapses_to_its_start_is_refused(path):
    with pytest.raises(ValueError, match="leader path: expected a point away from the start"):
        PathLeader(path, Pose2D(1.0, 2.0, 0.0), 0.3, 1.0, 0.4, 0.1)
