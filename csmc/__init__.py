"""Formation-control core: CSMC, baselines, metrics and the robot interface (Lin and Chen)."""

__version__ = "0.1.0"
