name: drawn-pool100
description: 'Conditions drawn from ranges, maps drawn per episode. Seen: 200 conditions
  (mild rain, dusk, light fog, wet roads, mild friction, mass, engine, brake and steering
  changes, light traffic) on 1,000 maps of 1-3 blocks. Heldout: the same ranges on
  1,000 other maps. Unseen: ice, heavy or weak cars, dense aggressive traffic, night,
  fog, heavy rain, on held-out maps.'
backend: metadrive
seen:
  family:
    count: 200
    seed: 1
    base:
      horizon: 1600
      horizon_per_m: 2.0
      horizon_min: 200
      map:
        lane_num: 2
        lane_width: 3.5
      route:
        kind: any
    ranges:
      traffic.vehicle_density:
      - 0.0
      - 0.12
      traffic.behaviour:
        choice:
        - normal
        - normal
        - cautious
      weather.preset:
        choice:
        - clear
        - cloudy
        - wet
      weather.precipitation:
      - 0
      - 30
      weather.fog_density:
      - 0
      - 30
      weather.sun_altitude:
      - 0
      - 60
      vehicle.tyre_friction:
      - 0.75
      - 1.0
      vehicle.mass:
      - 1000
      - 1400
      vehicle.engine_force:
      - 700
      - 950
      vehicle.brake_force:
      - 100
      - 160
      vehicle.max_steering:
      - 35
      - 45
    pool:
      seeds:
      - 0
      - 99
      num_blocks:
      - 1
      - 3
unseen:
- name: unseen-ice
  map:
    blocks: null
    num_blocks: null
    seed: 0
    lane_num: 2
    lane_width: 3.5
    town: null
    spawn_lane: null
    pool:
      seeds:
      - 20000
      - 20999
      num_blocks:
      - 1
      - 3
      blocks: null
      spawn_lanes: null
  route:
    kind: any
    start: null
    end: null
    length: null
  traffic:
    vehicle_density: 0.05
    vehicles: null
    pedestrians: 0
    obstacles: 0.0
    behaviour: normal
  weather:
    preset: clear
    precipitation: null
    wetness: null
    fog_density: null
    sun_altitude: null
    cloudiness: null
  vehicle:
    engine_force: null
    brake_force: null
    max_steering: null
    tyre_friction: 0.4
    mass: null
  horizon: 1600
  horizon_per_m: 2.0
  horizon_min: 200
- name: unseen-heavy
  map:
    blocks: null
    num_blocks: null
    seed: 0
    lane_num: 2
    lane_width: 3.5
    town: null
    spawn_lane: null
    pool:
      seeds:
      - 20000
      - 20999
      num_blocks:
      - 1
      - 3
      blocks: null
      spawn_lanes: null
  route:
    kind: any
    start: null
    end: null
    length: null
  traffic:
    vehicle_density: 0.05
    vehicles: null
    pedestrians: 0
    obstacles: 0.0
    behaviour: normal
  weather:
    preset: clear
    precipitation: null
    wetness: null
    fog_density: null
    sun_altitude: null
    cloudiness: null
  vehicle:
    engine_force: 900.0
    brake_force: null
    max_steering: null
    tyre_friction: null
    mass: 2200.0
  horizon: 1600
  horizon_per_m: 2.0
  horizon_min: 200
- name: unseen-weak
  map:
    blocks: null
    num_blocks: null
    seed: 0
    lane_num: 2
    lane_width: 3.5
    town: null
    spawn_lane: null
    pool:
      seeds:
      - 20000
      - 20999
      num_blocks:
      - 1
      - 3
      blocks: null
      spawn_lanes: null
  route:
    kind: any
    start: null
    end: null
    length: null
  traffic:
    vehicle_density: 0.05
    vehicles: null
    pedestrians: 0
    obstacles: 0.0
    behaviour: normal
  weather:
    preset: clear
    precipitation: null
    wetness: null
    fog_density: null
    sun_altitude: null
    cloudiness: null
  vehicle:
    engine_force: 450.0
    brake_force: 80.0
    max_steering: null
    tyre_friction: null
    mass: null
  horizon: 1600
  horizon_per_m: 2.0
  horizon_min: 200
- name: unseen-dense
  map:
    blocks: null
    num_blocks: null
    seed: 0
    lane_num: 2
    lane_width: 3.5
    town: null
    spawn_lane: null
    pool:
      seeds:
      - 20000
      - 20999
      num_blocks:
      - 1
      - 3
      blocks: null
      spawn_lanes: null
  route:
    kind: any
    start: null
    end: null
    length: null
  traffic:
    vehicle_density: 0.2
    vehicles: null
    pedestrians: 0
    obstacles: 0.0
    behaviour: normal
  weather:
    preset: clear
    precipitation: null
    wetness: null
    fog_density: null
    sun_altitude: null
    cloudiness: null
  vehicle:
    engine_force: null
    brake_force: null
    max_steering: null
    tyre_friction: null
    mass: null
  horizon: 1600
  horizon_per_m: 3.0
  horizon_min: 200
- name: unseen-aggressive
  map:
    blocks: null
    num_blocks: null
    seed: 0
    lane_num: 2
    lane_width: 3.5
    town: null
    spawn_lane: null
    pool:
      seeds:
      - 20000
      - 20999
      num_blocks:
      - 1
      - 3
      blocks: null
      spawn_lanes: null
  route:
    kind: any
    start: null
    end: null
    length: null
  traffic:
    vehicle_density: 0.12
    vehicles: null
    pedestrians: 0
    obstacles: 0.0
    behaviour: aggressive
  weather:
    preset: clear
    precipitation: null
    wetness: null
    fog_density: null
    sun_altitude: null
    cloudiness: null
  vehicle:
    engine_force: null
    brake_force: null
    max_steering: null
    tyre_friction: null
    mass: null
  horizon: 1600
  horizon_per_m: 2.0
  horizon_min: 200
- name: unseen-night
  map:
    blocks: null
    num_blocks: null
    seed: 0
    lane_num: 2
    lane_width: 3.5
    town: null
    spawn_lane: null
    pool:
      seeds:
      - 20000
      - 20999
      num_blocks:
      - 1
      - 3
      blocks: null
      spawn_lanes: null
  route:
    kind: any
    start: null
    end: null
    length: null
  traffic:
    vehicle_density: 0.05
    vehicles: null
    pedestrians: 0
    obstacles: 0.0
    behaviour: normal
  weather:
    preset: night
    precipitation: null
    wetness: null
    fog_density: null
    sun_altitude: null
    cloudiness: null
  vehicle:
    engine_force: null
    brake_force: null
    max_steering: null
    tyre_friction: null
    mass: null
  horizon: 1600
  horizon_per_m: 2.0
  horizon_min: 200
- name: unseen-fog
  map:
    blocks: null
    num_blocks: null
    seed: 0
    lane_num: 2
    lane_width: 3.5
    town: null
    spawn_lane: null
    pool:
      seeds:
      - 20000
      - 20999
      num_blocks:
      - 1
      - 3
      blocks: null
      spawn_lanes: null
  route:
    kind: any
    start: null
    end: null
    length: null
  traffic:
    vehicle_density: 0.05
    vehicles: null
    pedestrians: 0
    obstacles: 0.0
    behaviour: normal
  weather:
    preset: fog
    precipitation: null
    wetness: null
    fog_density: 80.0
    sun_altitude: null
    cloudiness: null
  vehicle:
    engine_force: null
    brake_force: null
    max_steering: null
    tyre_friction: null
    mass: null
  horizon: 1600
  horizon_per_m: 2.0
  horizon_min: 200
- name: unseen-heavy-rain
  map:
    blocks: null
    num_blocks: null
    seed: 0
    lane_num: 2
    lane_width: 3.5
    town: null
    spawn_lane: null
    pool:
      seeds:
      - 20000
      - 20999
      num_blocks:
      - 1
      - 3
      blocks: null
      spawn_lanes: null
  route:
    kind: any
    start: null
    end: null
    length: null
  traffic:
    vehicle_density: 0.05
    vehicles: null
    pedestrians: 0
    obstacles: 0.0
    behaviour: normal
  weather:
    preset: heavy_rain
    precipitation: null
    wetness: null
    fog_density: null
    sun_altitude: null
    cloudiness: null
  vehicle:
    engine_force: null
    brake_force: null
    max_steering: null
    tyre_friction: null
    mass: null
  horizon: 1600
  horizon_per_m: 2.0
  horizon_min: 200
- name: unseen-twitchy
  map:
    blocks: null
    num_blocks: null
    seed: 0
    lane_num: 2
    lane_width: 3.5
    town: null
    spawn_lane: null
    pool:
      seeds:
      - 20000
      - 20999
      num_blocks:
      - 1
      - 3
      blocks: null
      spawn_lanes: null
  route:
    kind: any
    start: null
    end: null
    length: null
  traffic:
    vehicle_density: 0.05
    vehicles: null
    pedestrians: 0
    obstacles: 0.0
    behaviour: normal
  weather:
    preset: clear
    precipitation: null
    wetness: null
    fog_density: null
    sun_altitude: null
    cloudiness: null
  vehicle:
    engine_force: null
    brake_force: 200.0
    max_steering: 60.0
    tyre_friction: null
    mass: null
  horizon: 1600
  horizon_per_m: 2.0
  horizon_min: 200
- name: unseen-light-fast
  map:
    blocks: null
    num_blocks: null
    seed: 0
    lane_num: 2
    lane_width: 3.5
    town: null
    spawn_lane: null
    pool:
      seeds:
      - 20000
      - 20999
      num_blocks:
      - 1
      - 3
      blocks: null
      spawn_lanes: null
  route:
    kind: any
    start: null
    end: null
    length: null
  traffic:
    vehicle_density: 0.05
    vehicles: null
    pedestrians: 0
    obstacles: 0.0
    behaviour: normal
  weather:
    preset: clear
    precipitation: null
    wetness: null
    fog_density: null
    sun_altitude: null
    cloudiness: null
  vehicle:
    engine_force: 1300.0
    brake_force: null
    max_steering: null
    tyre_friction: null
    mass: 750.0
  horizon: 1600
  horizon_per_m: 2.0
  horizon_min: 200
- name: unseen-night-rain-slippery
  map:
    blocks: null
    num_blocks: null
    seed: 0
    lane_num: 2
    lane_width: 3.5
    town: null
    spawn_lane: null
    pool:
      seeds:
      - 20000
      - 20999
      num_blocks:
      - 1
      - 3
      blocks: null
      spawn_lanes: null
  route:
    kind: any
    start: null
    end: null
    length: null
  traffic:
    vehicle_density: 0.1
    vehicles: null
    pedestrians: 0
    obstacles: 0.0
    behaviour: normal
  weather:
    preset: night_rain
    precipitation: null
    wetness: null
    fog_density: null
    sun_altitude: null
    cloudiness: null
  vehicle:
    engine_force: null
    brake_force: null
    max_steering: null
    tyre_friction: 0.6
    mass: null
  horizon: 1600
  horizon_per_m: 2.0
  horizon_min: 200
validation:
- name: validation-slippery
  map:
    blocks: null
    num_blocks: null
    seed: 0
    lane_num: 2
    lane_width: 3.5
    town: null
    spawn_lane: null
    pool:
      seeds:
      - 30000
      - 30999
      num_blocks:
      - 1
      - 3
      blocks: null
      spawn_lanes: null
  route:
    kind: any
    start: null
    end: null
    length: null
  traffic:
    vehicle_density: 0.05
    vehicles: null
    pedestrians: 0
    obstacles: 0.0
    behaviour: normal
  weather:
    preset: clear
    precipitation: null
    wetness: null
    fog_density: null
    sun_altitude: null
    cloudiness: null
  vehicle:
    engine_force: null
    brake_force: null
    max_steering: null
    tyre_friction: 0.52
    mass: null
  horizon: 1600
  horizon_per_m: 2.0
  horizon_min: 200
- name: validation-mist
  map:
    blocks: null
    num_blocks: null
    seed: 0
    lane_num: 2
    lane_width: 3.5
    town: null
    spawn_lane: null
    pool:
      seeds:
      - 30000
      - 30999
      num_blocks:
      - 1
      - 3
      blocks: null
      spawn_lanes: null
  route:
    kind: any
    start: null
    end: null
    length: null
  traffic:
    vehicle_density: 0.05
    vehicles: null
    pedestrians: 0
    obstacles: 0.0
    behaviour: normal
  weather:
    preset: cloudy
    precipitation: null
    wetness: null
    fog_density: 50.0
    sun_altitude: null
    cloudiness: null
  vehicle:
    engine_force: null
    brake_force: null
    max_steering: null
    tyre_friction: null
    mass: null
  horizon: 1600
  horizon_per_m: 2.0
  horizon_min: 200
- name: validation-heavier
  map:
    blocks: null
    num_blocks: null
    seed: 0
    lane_num: 2
    lane_width: 3.5
    town: null
    spawn_lane: null
    pool:
      seeds:
      - 30000
      - 30999
      num_blocks:
      - 1
      - 3
      blocks: null
      spawn_lanes: null
  route:
    kind: any
    start: null
    end: null
    length: null
  traffic:
    vehicle_density: 0.05
    vehicles: null
    pedestrians: 0
    obstacles: 0.0
    behaviour: normal
  weather:
    preset: clear
    precipitation: null
    wetness: null
    fog_density: null
    sun_altitude: null
    cloudiness: null
  vehicle:
    engine_force: 900.0
    brake_force: null
    max_steering: null
    tyre_friction: null
    mass: 1950.0
  horizon: 1600
  horizon_per_m: 2.0
  horizon_min: 200
- name: validation-showers
  map:
    blocks: null
    num_blocks: null
    seed: 0
    lane_num: 2
    lane_width: 3.5
    town: null
    spawn_lane: null
    pool:
      seeds:
      - 30000
      - 30999
      num_blocks:
      - 1
      - 3
      blocks: null
      spawn_lanes: null
  route:
    kind: any
    start: null
    end: null
    length: null
  traffic:
    vehicle_density: 0.05
    vehicles: null
    pedestrians: 0
    obstacles: 0.0
    behaviour: normal
  weather:
    preset: cloudy
    precipitation: 45.0
    wetness: 60.0
    fog_density: null
    sun_altitude: null
    cloudiness: null
  vehicle:
    engine_force: null
    brake_force: null
    max_steering: null
    tyre_friction: null
    mass: null
  horizon: 1600
  horizon_per_m: 2.0
  horizon_min: 200
- name: validation-underpowered
  map:
    blocks: null
    num_blocks: null
    seed: 0
    lane_num: 2
    lane_width: 3.5
    town: null
    spawn_lane: null
    pool:
      seeds:
      - 30000
      - 30999
      num_blocks:
      - 1
      - 3
      blocks: null
      spawn_lanes: null
  route:
    kind: any
    start: null
    end: null
    length: null
  traffic:
    vehicle_density: 0.05
    vehicles: null
    pedestrians: 0
    obstacles: 0.0
    behaviour: normal
  weather:
    preset: clear
    precipitation: null
    wetness: null
    fog_density: null
    sun_altitude: null
    cloudiness: null
  vehicle:
    engine_force: 560.0
    brake_force: 90.0
    max_steering: null
    tyre_friction: null
    mass: null
  horizon: 1600
  horizon_per_m: 2.0
  horizon_min: 200
- name: validation-twilight
  map:
    blocks: null
    num_blocks: null
    seed: 0
    lane_num: 2
    lane_width: 3.5
    town: null
    spawn_lane: null
    pool:
      seeds:
      - 30000
      - 30999
      num_blocks:
      - 1
      - 3
      blocks: null
      spawn_lanes: null
  route:
    kind: any
    start: null
    end: null
    length: null
  traffic:
    vehicle_density: 0.05
    vehicles: null
    pedestrians: 0
    obstacles: 0.0
    behaviour: normal
  weather:
    preset: dusk
    precipitation: null
    wetness: null
    fog_density: null
    sun_altitude: -25.0
    cloudiness: null
  vehicle:
    engine_force: null
    brake_force: null
    max_steering: null
    tyre_friction: null
    mass: null
  horizon: 1600
  horizon_per_m: 2.0
  horizon_min: 200
- name: validation-sluggish
  map:
    blocks: null
    num_blocks: null
    seed: 0
    lane_num: 2
    lane_width: 3.5
    town: null
    spawn_lane: null
    pool:
      seeds:
      - 30000
      - 30999
      num_blocks:
      - 1
      - 3
      blocks: null
      spawn_lanes: null
  route:
    kind: any
    start: null
    end: null
    length: null
  traffic:
    vehicle_density: 0.05
    vehicles: null
    pedestrians: 0
    obstacles: 0.0
    behaviour: normal
  weather:
    preset: clear
    precipitation: null
    wetness: null
    fog_density: null
    sun_altitude: null
    cloudiness: null
  vehicle:
    engine_force: null
    brake_force: null
    max_steering: 30.0
    tyre_friction: null
    mass: null
  horizon: 1600
  horizon_per_m: 2.0
  horizon_min: 200
sampled:
  family:
    count: 12
    seed: 15
    base:
      horizon: 1600
      horizon_per_m: 2.5
      horizon_min: 200
      map:
        lane_num: 2
        lane_width: 3.5
      route:
        kind: any
    ranges:
      traffic.vehicle_density:
      - 0.125
      - 0.15
      weather.preset:
        choice:
        - rain
        - fog
        - dusk
        - night
      vehicle.tyre_friction:
      - 0.6
      - 0.72
      vehicle.mass:
      - 1500
      - 1800
      vehicle.engine_force:
      - 1000
      - 1200
      vehicle.max_steering:
      - 47
      - 55
    pool:
      seeds:
      - 40000
      - 40999
      num_blocks:
      - 1
      - 3
heldout:
  family:
    count: 100
    seed: 2
    base:
      horizon: 1600
      horizon_per_m: 2.0
      horizon_min: 200
      map:
        lane_num: 2
        lane_width: 3.5
      route:
        kind: any
    ranges:
      traffic.vehicle_density:
      - 0.0
      - 0.12
      traffic.behaviour:
        choice:
        - normal
        - normal
        - cautious
      weather.preset:
        choice:
        - clear
        - cloudy
        - wet
      weather.precipitation:
      - 0
      - 30
      weather.fog_density:
      - 0
      - 30
      weather.sun_altitude:
      - 0
      - 60
      vehicle.tyre_friction:
      - 0.75
      - 1.0
      vehicle.mass:
      - 1000
      - 1400
      vehicle.engine_force:
      - 700
      - 950
      vehicle.brake_force:
      - 100
      - 160
      vehicle.max_steering:
      - 35
      - 45
    pool:
      seeds:
      - 10000
      - 10999
      num_blocks:
      - 1
      - 3
