name: corridor
description: >
  A straight corridor 1.2 m wide between the wall faces and 10 m long (walls from x = 4 to
  x = 14). At scale 1 the triangle of radius 0.6 puts its rear followers 0.52 m off the centre
  line, so their 0.15 m footprints overlap the walls: the nominal formation cannot pass. At
  s_min = 0.6 they clear the walls by 0.14 m.
duration: 80
rates: {physics: 240, control: 50, lidar: 10}
map:
  bounds: [[-2, -3], [21, 3]]
  walls:
    - {from: [4, 0.65], to: [14, 0.65], thickness: 0.1}
    - {from: [4, -0.65], to: [14, -0.65], thickness: 0.1}
formation: {shape: triangle, radius: 0.6}
topology: complete
controller: csmc
leader:
  start: [0, 0, 0]
  goal: [19, 0]
  waypoints: [[19, 0]]
  max_speed: 0.3
scaling: {s_min: 0.6, s_max: 1.0, d_safety: 0.25}
start: {position_noise: 0.05, heading_noise_deg: 5}
seed: 0
