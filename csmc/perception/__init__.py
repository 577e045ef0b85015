"""Perception for the virtual leader and the followers: LiDAR fusion, adaptive scale (Eq. 28), APF."""

from csmc.perception.apf import (
    LEADER_APF,
    RepulsionCache,
    RepulsionConfig,
    adjust_follower,
    corrected_navigation,
    leader_correction,
    push,
    repulsion,
    scaled_correction,
)
from csmc.perception.fusion import FusedScan, FusionConfig, fuse_scans
from csmc.perception.scaling import AdaptiveScaling, ScaleFilter, ScalingConfig, compare_modes, raw_scale

__all__ = [
    "LEADER_APF",
    "AdaptiveScaling",
    "FusedScan",
    "FusionConfig",
    "RepulsionCache",
    "RepulsionConfig",
    "ScaleFilter",
    "ScalingConfig",
    "adjust_follower",
    "compare_modes",
    "corrected_navigation",
    "fuse_scans",
    "leader_correction",
    "raw_scale",
    "push",
    "repulsion",
    "scaled_correction",
]
