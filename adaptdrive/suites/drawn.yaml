# Tasks as conditions, scenarios drawn (issue 22). Each task is a driving condition (weather and
# light, vehicle dynamics, traffic); every episode draws its map from the task's pool, from the
# episode's reset seed (docs/tasks.md). Groups and their map pools, disjoint by construction:
#   seen        200 conditions from the seen ranges, on 1,000 maps (map seeds 0-999, 1-3 blocks of
#               MetaDrive's default block distribution: C S r R X T O)
#   heldout     100 conditions from the same ranges, on 1,000 other maps (10000-10999): map
#               generalisation alone
#   unseen      11 conditions outside the seen ranges, on held-out maps (20000-20999)
#   validation  7 conditions, each one shift beyond the seen ranges and milder than the unseen ones, on
#               maps of their own (30000-30999), for choosing test-time rules
#   sampled     12 conditions drawn from ranges outside the seen ones, on maps of their own
#               (40000-40999): a second unseen distribution (issue 24)
# Horizon: 2 steps per metre of the drawn route, at least 200, at most 1,600 (docs/tasks.md, "The
# horizon rule"): 1.4x the IDM driver's 95th-percentile 1.32 steps per metre is 1.85.
#
# Feasibility, measured (benchmarks/results/taskcheck_drawn.json; `adaptdrive tasks check drawn
# --observation state --retry-speed 20`, 100 draws per family on 98 distinct maps each): the share
# of draws MetaDrive's IDM driver finishes within the horizon at 30 km/h, or driven again at 20 km/h
# where it did not (at 30 km/h it grazes the kerb in roundabouts, which counts as off road):
#   seen 0.97 (0.92 at 30 km/h), heldout 0.95 (0.84), unseen 129 of 130 (every condition >= 0.95;
#   0.92 at 30 km/h), sampled 0.90 (0.77; taskcheck_sampled.json), validation: each of its 7 conditions
#   >= 0.9 of 10 draws (taskcheck_validation.json; the seen-range family it replaced: 0.91 of 100).
#   Infeasible training draws are kept (docs/tasks.md).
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
  # What the test-time rules are chosen on (issue 23): 7 conditions, each one shift beyond the seen ranges,
  # milder than the unseen condition of its kind and outside the sampled family's ranges (so choosing on them
  # tunes on neither evaluated group), on maps of their own (30000-30999). Until 2026-12-21 this was a family
  # of 50 conditions from the seen ranges: Pre-RL drove them at 0.83 before adapting, so the selection
  # could only tell which rules do no harm, not which improve on a shift. A denser-traffic condition was
  # tried and dropped: the IDM driver finished 6/10 draws at density 0.17, 16/20 at 0.16 (15/20 with
  # cautious traffic) and 16/20 at 0.14, below the 0.9 a shipped group must reach. IDM over 10 draws
  # each (`adaptdrive tasks check drawn --observation state --retry-speed 20 --groups validation
  # --episodes 10`, benchmarks/results/taskcheck_validation.json): see docs/tasks.md.
  - {name: validation-slippery,  vehicle: {tyre_friction: 0.52}, traffic: {vehicle_density: 0.05}, map: &val_maps {pool: {seeds: [30000, 30999], num_blocks: [1, 3]}}}
  - {name: validation-mist,      weather: {preset: cloudy, fog_density: 50}, traffic: {vehicle_density: 0.05}, map: *val_maps}
  - {name: validation-heavier,   vehicle: {mass: 1950, engine_force: 900}, traffic: {vehicle_density: 0.05}, map: *val_maps}
  - {name: validation-showers,   weather: {preset: cloudy, precipitation: 45, wetness: 60}, traffic: {vehicle_density: 0.05}, map: *val_maps}
  - {name: validation-underpowered, vehicle: {engine_force: 560, brake_force: 90}, traffic: {vehicle_density: 0.05}, map: *val_maps}
  - {name: validation-twilight,  weather: {preset: dusk, sun_altitude: -25}, traffic: {vehicle_density: 0.05}, map: *val_maps}
  - {name: validation-sluggish,  vehicle: {max_steering: 30}, traffic: {vehicle_density: 0.05}, map: *val_maps}
unseen:
  # each one outside the seen ranges in one or two ways; every one on the held-out maps 20000-20999.
  # IDM driver, 10 episodes each (20 for dense and aggressive), 30 then 20 km/h: all 10/10 but aggressive
  # 19/20. Dense *and* aggressive traffic was tried and dropped: at density 0.3 the IDM driver finished
  # 7/10, at 0.22 16/20 (collisions), and dense normal traffic at 0.25 16/20 (collisions, and jams that
  # 2 steps per metre truncated); so dense is 0.2 with 3 steps per metre (the IDM driver waits in
  # traffic: up to 1,110 steps), aggressive (45 km/h, 0.8 s gaps) is 0.12, each beyond the seen traffic.
  - {name: unseen-ice,         vehicle: {tyre_friction: 0.4}, traffic: {vehicle_density: 0.05}, map: &unseen_maps {pool: {seeds: [20000, 20999], num_blocks: [1, 3]}}}
  - {name: unseen-heavy,       vehicle: {mass: 2200, engine_force: 900}, traffic: {vehicle_density: 0.05}, map: *unseen_maps}
  - {name: unseen-weak,        vehicle: {engine_force: 450, brake_force: 80}, traffic: {vehicle_density: 0.05}, map: *unseen_maps}
  - {name: unseen-dense,       traffic: {vehicle_density: 0.2}, horizon_per_m: 3.0, map: *unseen_maps}
  - {name: unseen-aggressive,  traffic: {vehicle_density: 0.12, behaviour: aggressive}, map: *unseen_maps}
  - {name: unseen-night,       weather: {preset: night}, traffic: {vehicle_density: 0.05}, map: *unseen_maps}
  - {name: unseen-fog,         weather: {preset: fog, fog_density: 80}, traffic: {vehicle_density: 0.05}, map: *unseen_maps}
  - {name: unseen-heavy-rain,  weather: {preset: heavy_rain}, traffic: {vehicle_density: 0.05}, map: *unseen_maps}
  - {name: unseen-twitchy,     vehicle: {max_steering: 60, brake_force: 200}, traffic: {vehicle_density: 0.05}, map: *unseen_maps}
  - {name: unseen-light-fast,  vehicle: {mass: 750, engine_force: 1300}, traffic: {vehicle_density: 0.05}, map: *unseen_maps}
  - {name: unseen-night-rain-slippery, weather: {preset: night_rain}, vehicle: {tyre_friction: 0.6}, traffic: {vehicle_density: 0.1}, map: *unseen_maps}
sampled:
  # A second unseen distribution, drawn rather than listed (the paper run v4 adapts on it beside the
  # listed unseen conditions). Every condition is outside the seen ranges in five ways at once -- denser
  # traffic, lower tyre friction, a heavier car with more engine force and more steering -- under rain,
  # fog, dusk or night, where each listed unseen condition changes one or two things; on held-out maps
  # of its own (40000-40999, disjoint from every other pool). 2.5 steps per metre: the denser traffic
  # slows the route (the listed dense condition needed 3 at density 0.2). Feasibility, measured
  # 2026-12-21 (`adaptdrive tasks check drawn --observation state --retry-speed 20 --groups sampled
  # --episodes 3`, benchmarks/results/taskcheck_sampled.json): at traffic 0.13-0.18 IDM finished 87 of 100
  # draws (5 collisions, 8 off road), below the 0.9 a shipped family must reach; at 0.125-0.15 (still
  # beyond the seen 0.12) **90 of 100** (77 at its first speed; 3 collisions, 7 off road). The rest is the
  # maps: of the draws failed at 0.12-0.15, 5 of 9 (roundabouts, intersections) fail under default
  # conditions too, and no single shift (steering, mass, engine, friction, weather) rescues them.
  # The other fields' draws are unchanged by the density range (same seed, same order).
  # seed 15: the first seed in 1-40 whose first 8 draws (the 8 the paper run adapts on) have each of
  # the four weathers twice (chosen on the drawn conditions only, nothing was driven).
  family:
    count: 12
    seed: 15
    base: {horizon_per_m: 2.5}
    ranges:
      traffic.vehicle_density: [0.125, 0.15]  # seen 0-0.12; unseen-dense 0.2
      weather.preset: {choice: [rain, fog, dusk, night]}
      vehicle.tyre_friction: [0.6, 0.72]      # seen 0.75-1.0; unseen-ice 0.4
      vehicle.mass: [1500, 1800]              # seen 1000-1400; unseen-heavy 2200
      vehicle.engine_force: [1000, 1200]      # seen 700-950; unseen-light-fast 1300 (with 750 kg)
      vehicle.max_steering: [47, 55]          # seen 35-45; unseen-twitchy 60
    pool: {seeds: [40000, 40999], num_blocks: [1, 3]}
