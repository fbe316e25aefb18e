# Quadrotor ascent-cruise-descent, 40 s of flight (cf. the paper's Figs. 5 and 6).
# Frame: x east, y north, z up [m]; SI units throughout.
# Vehicle: a ~1.5 kg quadrotor (450-size frame with battery). The paper gives no numbers; we take
# an effective drag area C_D*S = 1.0 * 0.1 m^2 (frontal area of the frame, arms and battery,
# consistent with measured quadrotor drag of ~0.05-0.15 m^2) and gains that place the tracking
# poles at -1 rad/s (s^2 + (K_a + Lambda_q) s + Lambda_q K_q), a typical outer-loop bandwidth.
name: paper_quadrotor
description: Ascent to 20 m, 100 m cruise, descent; moderate low-altitude turbulence.
vehicle:
  type: quadrotor
  mass: 1.5
  air_density: 1.225
  reference_area: 0.1
  drag_coefficient: 1.0
  gains: {k_q: 1.0, k_a: 1.0, lambda_q: 1.0}
wind:
  mean: [0.0, 0.0, 0.0]
  # sigma and L per inertial axis (x, y, z); of the order of MIL-F-8785C light-to-moderate
  # turbulence at 20 m (sigma_u ~ 1.5-2 m/s, L_u ~ 100+ m, sigma_w ~ 1 m/s, L_w ~ 20 m)
  gusts:
    sigma: [1.5, 1.5, 1.0]
    length: [100.0, 100.0, 20.0]
  airspeed_floor: 1.0
initial:
  std: {x: 0.0, y: 0.0, z: 0.0}
plan:
  waypoints:
    - [0.0, 0.0, 0.0]
    - [10.0, 0.0, 20.0]
    - [110.0, 0.0, 20.0]
    - [120.0, 0.0, 0.0]
  times: [1.0, 10.0, 30.0, 39.0]
  blend_time: 2.0
beta: 0.999
time: {dt: 0.01, lc_dt: 0.1}
monte_carlo: {runs: 10000, keep_samples: 30}
seed: 1
