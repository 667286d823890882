# Tasks as conditions, scenarios drawn (issue 22). Each task is a driving condition (weather and
# light, vehicle dynamics, traffic); every episode draws its map from the task's pool, from the
# episode's reset seed (docs/tasks.md). Groups and their map pools, disjoint by construction:
#   seen        200 conditions from the seen ranges, on 1,000 maps (map seeds 0-999, 1-3 blocks of
#               MetaDrive's default block distribution: C S r R X T O)
#   heldout     100 conditions from the same ranges, on 1,000 other maps (10000-10999): map
#               generalisation alone
#   unseen      10 conditions outside the seen ranges, on held-out maps (20000-20999)
#   validation  50 conditions from the seen ranges, on maps of their own (30000-30999), for tuning
# Horizon: 2 steps per metre of the drawn route, at least 200, at most 1,600 (docs/tasks.md, "The
# horizon rule").
name: drawn
backend: metadrive
description: >-
  Conditions drawn from ranges, maps drawn per episode. Seen: 200 conditions (mild rain, dusk,
  light fog, wet roads, mild friction, mass, engine, brake and steering changes, light traffic)
  on 1,000 maps of 1-3 blocks. Heldout: the same ranges on 1,000 other maps. Unseen: ice,
  heavy or weak cars, dense aggressive traffic, night, fog, heavy rain, on held-out maps.
defaults:
  horizon: 1600
  horizon_per_m: 2.0
  horizon_min: 200
  map: {lane_num: 2, lane_width: 3.5}
  route: {kind: any}
seen:
  family:
    count: 200
    seed: 1
    ranges: &seen_ranges
      traffic.vehicle_density: [0.0, 0.12]
      traffic.behaviour: {choice: [normal, normal, cautious]}
      weather.preset: {choice: [clear, cloudy, wet]}
      weather.precipitation: [0, 30]      # mild rain: view dropout up to 0.06
      weather.fog_density: [0, 30]        # light fog: visibility 1.41 -> 1.06 of the half view
      weather.sun_altitude: [0, 60]       # day to dusk: darkness up to 0.25
      vehicle.tyre_friction: [0.75, 1.0]  # x the wetness factor (wet: 0.76)
      vehicle.mass: [1000, 1400]
      vehicle.engine_force: [700, 950]
      vehicle.brake_force: [100, 160]
      vehicle.max_steering: [35, 45]
    pool: {seeds: [0, 999], num_blocks: [1, 3]}
heldout:
  family:
    count: 100
    seed: 2
    ranges: *seen_ranges
    pool: {seeds: [10000, 10999], num_blocks: [1, 3]}
validation:
  family:
    count: 50
    seed: 3
    ranges: *seen_ranges
    pool: {seeds: [30000, 30999], num_blocks: [1, 3]}
unseen:
  # each one outside the seen ranges in one or two ways; every one on the held-out maps 20000-20999
  - {name: unseen-ice,         vehicle: {tyre_friction: 0.4}, traffic: {vehicle_density: 0.05}, map: &unseen_maps {pool: {seeds: [20000, 20999], num_blocks: [1, 3]}}}
  - {name: unseen-heavy,       vehicle: {mass: 2200, engine_force: 900}, traffic: {vehicle_density: 0.05}, map: *unseen_maps}
  - {name: unseen-weak,        vehicle: {engine_force: 450, brake_force: 80}, traffic: {vehicle_density: 0.05}, map: *unseen_maps}
  - {name: unseen-dense-aggressive, traffic: {vehicle_density: 0.3, behaviour: aggressive}, map: *unseen_maps}
  - {name: unseen-night,       weather: {preset: night}, traffic: {vehicle_density: 0.05}, map: *unseen_maps}
  - {name: unseen-fog,         weather: {preset: fog, fog_density: 80}, traffic: {vehicle_density: 0.05}, map: *unseen_maps}
  - {name: unseen-heavy-rain,  weather: {preset: heavy_rain}, traffic: {vehicle_density: 0.05}, map: *unseen_maps}
  - {name: unseen-twitchy,     vehicle: {max_steering: 60, brake_force: 200}, traffic: {vehicle_density: 0.05}, map: *unseen_maps}
  - {name: unseen-light-fast,  vehicle: {mass: 750, engine_force: 1300}, traffic: {vehicle_density: 0.05}, map: *unseen_maps}
  - {name: unseen-night-rain-slippery, weather: {preset: night_rain}, vehicle: {tyre_friction: 0.6}, traffic: {vehicle_density: 0.1}, map: *unseen_maps}
