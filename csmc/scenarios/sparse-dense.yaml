name: sparse-dense
description: >
  An obstacle field whose density grows along a straight 24 m path: two obstacles 1.5 m or more
  off the path in the first third (x 3-9), four about 1.1 m off it in the middle (x 9-15), nine
  in the last third (x 15-21) leaving a 1.4 m passage. The formation must shrink as the field
  closes in.
duration: 100
rates: {physics: 240, control: 50, lidar: 10}
map:
  bounds: [[-2, -4], [26, 4]]
  cylinders:
    - {center: [5.0, 1.8], radius: 0.25}
    - {center: [10.0, 1.3], radius: 0.2}
    - {center: [12.5, -1.3], radius: 0.2}
    - {center: [16.0, 0.9], radius: 0.15}
    - {center: [17.5, -0.9], radius: 0.15}
    - {center: [19.0, 0.85], radius: 0.15}
    - {center: [20.5, -0.85], radius: 0.15}
  boxes:
    - {center: [7.5, -1.9], size: [0.5, 0.5], yaw: 20}
    - {center: [11.2, -1.4], size: [0.4, 0.4], yaw: 0}
    - {center: [13.8, 1.35], size: [0.4, 0.4], yaw: 45}
    - {center: [15.2, -0.95], size: [0.3, 0.3], yaw: 0}
    - {center: [16.8, -0.95], size: [0.3, 0.3], yaw: 30}
    - {center: [18.2, 0.9], size: [0.3, 0.3], yaw: 0}
    - {center: [19.8, -0.9], size: [0.3, 0.3], yaw: 15}
    - {center: [21.0, 0.9], size: [0.3, 0.3], yaw: 0}
formation: {shape: triangle, radius: 0.6}
topology: complete
controller: csmc
leader:
  start: [0, 0, 0]
  goal: [24, 0]
  waypoints: [[24, 0]]
  max_speed: 0.3
scaling: {s_min: 0.6, s_max: 1.0, d_safety: 0.25}
start: {position_noise: 0.05, heading_noise_deg: 5}
seed: 0
