# The paper's three-obstacle replanning example (section 4.2, Figs. 9 and 10).
# Frame: x east, y north, z up [m]; SI units. The declared plan flies straight from the start
# (-200, 0) to the goal (200, 0) at 30 m, through all three 100 m tall buildings; sutm finds it
# UNSAFE and replans with Algorithm 3 at beta = 0.999.
# Vehicle and gusts as in paper_quadrotor.yaml (the paper uses its quadrotor here).
name: paper_three_obstacles
description: Straight declared plan through three buildings; chance-constrained replanning.
vehicle:
  type: quadrotor
  mass: 1.5
  air_density: 1.225
  reference_area: 0.1
  drag_coefficient: 1.0
  gains: {k_q: 1.0, k_a: 1.0, lambda_q: 1.0}
wind:
  mean: [0.0, 0.0, 0.0]
  gusts:
    sigma: [1.5, 1.5, 1.0]
    length: [100.0, 100.0, 20.0]
plan:
  altitude: 30.0
  waypoints:
    - [-200.0, 0.0]
    - [200.0, 0.0]
  speed: 5.0
  blend_time: 2.0
obstacles:
  - {name: west, box: {center: [-110.0, -10.0], size: [40.0, 100.0]}, base: 0.0, top: 100.0}
  - {name: middle, box: {center: [0.0, 20.0], size: [40.0, 120.0]}, base: 0.0, top: 100.0}
  - {name: east, box: {center: [90.0, -25.0], size: [40.0, 110.0]}, base: 0.0, top: 100.0}
beta: 0.999
time: {dt: 0.01, lc_dt: 0.1}
scan: {check_interval: 0.1}
monte_carlo: {runs: 10000, keep_samples: 30}
planner:
  bounds: [[-250.0, 250.0], [-150.0, 150.0]]
  initial_buffer: 10.0
  outer_iterations: 12
  n_max: 3000
  n_conv: 300
  tol: 0.001
  step: 60.0
seed: 3
