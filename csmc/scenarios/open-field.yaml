name: open-field
description: >
  No obstacles. The virtual leader follows a curved path (a quarter circle of radius 4 m),
  then a straight leg and a sharp 90-degree turn to the left; three followers in a triangle.
duration: 90
rates: {physics: 240, control: 50, lidar: 10}
formation: {shape: triangle, radius: 0.6}
topology: complete
controller: csmc
leader:
  start: [0, 0, 0]
  max_speed: 0.3
  waypoints:
    - [1.035, 0.136]
    - [2.0, 0.536]
    - [2.828, 1.172]
    - [3.464, 2.0]
    - [3.864, 2.965]
    - [4.0, 4.0]
    - [4.0, 6.0]
    - [1.5, 6.0]
start: {position_noise: 0.1, heading_noise_deg: 10}
seed: 0
