"""PyBullet backend: URDF Mecanum robots, ray-batch LiDAR, scenario worlds."""
