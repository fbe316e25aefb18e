# Fixed-wing constant-altitude flight along a sinusoidal lateral path, 35 s (cf. the paper's
# Figs. 7 and 8). Frame: x east, y north, z up [m]; SI units, radians.
# Vehicle: a ~2 kg small fixed-wing UAS (1.6 m span hand-launched trainer class): S = 0.5 m^2,
# C_D0 = 0.03 and K = 0.05 (aspect ratio ~5, Oswald ~0.8 -> K = 1/(pi e AR) ~ 0.08 taken a bit
# lower for a clean airframe) give C_L ~ 0.2 and L/D ~ 10 at the 18 m/s cruise. The paper gives no
# numbers. Gains: heading loop ~ g kappa_mu / V ~ 1 rad/s, thrust lag 5 1/s, outer loops slower.
# The path: x = 18 t, y = 20 sin(2 pi t / 17.5), sampled every second (blended corners).
name: paper_fixedwing
description: 35 s constant-altitude sinusoidal lateral path at 18 m/s, 60 m altitude.
vehicle:
  type: fixed_wing
  mass: 2.0
  air_density: 1.225
  wing_area: 0.5
  cd0: 0.03
  k_induced: 0.05
  gains:
    kappa_mu: 2.0
    kappa_cl: 2.0
    kappa_t1: 5.0
    kappa_t2: 2.0
    kappa_h: 0.5
    kappa_eta: 0.4
    lambda_f: [0.8, 0.8]
wind:
  mean: [0.0, 0.0, 0.0]
  # Dryden u, v, w parameters from MIL-F-8785C low altitude at 60 m with a 20 ft wind of 7.7 m/s
  # (15 kt, "light" turbulence); converted to feet and back inside sutm.
  gusts:
    mil_f_8785c: {altitude: 60.0, w20: 7.7}
initial:
  std: {x: 0.5, y: 0.5, z: 0.5}
plan:
  altitude: 60.0
  waypoints:
    - [0.0, 0.0]
    - [18.0, 7.027]
    - [36.0, 13.159]
    - [54.0, 17.612]
    - [72.0, 19.819]
    - [90.0, 19.499]
    - [108.0, 16.691]
    - [126.0, 11.756]
    - [144.0, 5.321]
    - [162.0, -1.793]
    - [180.0, -8.678]
    - [198.0, -14.456]
    - [216.0, -18.391]
    - [234.0, -19.98]
    - [252.0, -19.021]
    - [270.0, -15.637]
    - [288.0, -10.258]
    - [306.0, -3.571]
    - [324.0, 3.571]
    - [342.0, 10.258]
    - [360.0, 15.637]
    - [378.0, 19.021]
    - [396.0, 19.98]
    - [414.0, 18.391]
    - [432.0, 14.456]
    - [450.0, 8.678]
    - [468.0, 1.793]
    - [486.0, -5.321]
    - [504.0, -11.756]
    - [522.0, -16.691]
    - [540.0, -19.499]
    - [558.0, -19.819]
    - [576.0, -17.612]
    - [594.0, -13.159]
    - [612.0, -7.027]
    - [630.0, -0.0]
  times: [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0, 13.0, 14.0, 15.0, 16.0, 17.0, 18.0, 19.0, 20.0, 21.0, 22.0, 23.0, 24.0, 25.0, 26.0, 27.0, 28.0, 29.0, 30.0, 31.0, 32.0, 33.0, 34.0, 35.0]
  blend_time: 1.0
beta: 0.999
time: {dt: 0.01, lc_dt: 0.1}
monte_carlo: {runs: 10000, keep_samples: 30}
seed: 2
