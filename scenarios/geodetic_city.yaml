# A delivery flight through a downtown given the way UTM data comes: a WGS84 origin, the plan in
# latitude/longitude and the buildings as a GeoJSON extract (scenarios/data/downtown.geojson, 28
# OSM-style buildings incl. an L-shaped tower and a MultiPolygon, made by
# scripts/make_geojson_extract.py). Local frame: ENU about the origin, x east, y north, z up [m].
# The quadrotor flies the street 10 m south of the origin eastwards at 30 m above ground, turns
# north up the next avenue, in a light headwind with MIL-F-8785C turbulence (W20 = 8 m/s).
# Every run writes DIR/geodetic_city_intent.json, the ASTM F3548 operational intent.
name: geodetic_city
description: Geodetic downtown delivery with GeoJSON buildings and an F3548 operational intent.
origin: {lat: 47.6097, lon: -122.3331, alt: -4.0}
buildings: {geojson: data/downtown.geojson, default_height: 20.0}
vehicle:
  type: quadrotor
  mass: 1.5
  air_density: 1.225
  reference_area: 0.1
  drag_coefficient: 1.0
  gains: {k_q: 1.0, k_a: 1.0, lambda_q: 1.0}
wind:
  mean: [-2.0, 0.0, 0.0]
  gusts:
    mil_f_8785c: {altitude: 30.0, w20: 8.0}
initial:
  std: {x: 0.3, y: 0.3, z: 0.3}
plan:
  start_time: "2026-06-01T14:00:00Z"
  altitude: 30.0
  waypoints:
    - {lat: 47.60961003, lon: -122.33549404}   # ENU (-180, -10)
    - {lat: 47.60961005, lon: -122.33216898}   # ENU (70, -10)
    - {lat: 47.61122901, lon: -122.33216895}   # ENU (70, 170)
  speed: 8.0
  blend_time: 3.0
beta: 0.999
time: {dt: 0.01, lc_dt: 0.1}
scan: {check_interval: 0.1}
monte_carlo: {runs: 2000, keep_samples: 20}
planner:
  bounds: [[-200.0, 200.0], [-200.0, 200.0]]
  initial_buffer: 3.0
seed: 16
