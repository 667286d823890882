# The embedded default (MetaDrive). Seen tasks: meta-training. Unseen tasks: test-time adaptation.
# As in the paper's split, unseen tasks differ from seen ones in map, traffic density, weather
# and vehicle, and (so that adaptation matters) in ways the first observations do not reveal:
# tyre friction, engine/brake force and mass, traffic behaviour, visibility.
name: urban
backend: metadrive
description: >-
  Short MetaDrive routes (2-3 blocks). Seen: 8 conditions, clear/cloudy/wet, light traffic,
  stock-ish vehicles. Unseen: 4 conditions on other maps with denser traffic, fog or night, icy
  or rainy roads, and a heavy underpowered or a twitchy vehicle.
defaults:
  horizon: 300
  map: {lane_num: 2, lane_width: 3.5}
seen:
  - {name: seen-straight-clear,  map: {blocks: "SS", seed: 0}, route: {kind: straight}, traffic: {vehicle_density: 0.05}, weather: {preset: clear}}
  - {name: seen-curve-cloudy,    map: {blocks: "SC", seed: 1}, route: {kind: any}, traffic: {vehicle_density: 0.05}, weather: {preset: cloudy}}
  - {name: seen-cross-clear,     map: {blocks: "SX", seed: 2}, route: {kind: any}, traffic: {vehicle_density: 0.1}, weather: {preset: clear}}
  - {name: seen-curve-wet,       map: {blocks: "CS", seed: 3}, route: {kind: any}, traffic: {vehicle_density: 0.05}, weather: {preset: wet}, vehicle: {tyre_friction: 0.8}}
  - {name: seen-t-clear,         map: {blocks: "ST", seed: 4}, route: {kind: any}, traffic: {vehicle_density: 0.1}, weather: {preset: clear}, vehicle: {engine_force: 900}}
  - {name: seen-random2-cloudy,  map: {num_blocks: 2, seed: 5}, route: {kind: any}, traffic: {vehicle_density: 0.05}, weather: {preset: cloudy}, vehicle: {brake_force: 150}}
  - {name: seen-random2-dusk,    map: {num_blocks: 2, seed: 6}, route: {kind: any}, traffic: {vehicle_density: 0.1}, weather: {preset: dusk}}
  - {name: seen-straight-wet,    map: {blocks: "SS", seed: 7}, route: {kind: straight}, traffic: {vehicle_density: 0.1, obstacles: 0.1}, weather: {preset: wet}, vehicle: {mass: 1300}}
unseen:
  - {name: unseen-ice-fog,       map: {blocks: "SC", seed: 11}, route: {kind: any}, traffic: {vehicle_density: 0.15}, weather: {preset: fog}, vehicle: {tyre_friction: 0.45}}
  - {name: unseen-heavy-night,   map: {blocks: "SX", seed: 12}, route: {kind: any}, traffic: {vehicle_density: 0.2, behaviour: aggressive}, weather: {preset: night}, vehicle: {engine_force: 500, mass: 1800}}
  - {name: unseen-twitchy-rain,  map: {num_blocks: 3, seed: 13}, route: {kind: any}, traffic: {vehicle_density: 0.15}, weather: {preset: rain}, vehicle: {max_steering: 60, brake_force: 80}}
  - {name: unseen-dense-clear,   map: {blocks: "CT", seed: 14}, route: {kind: any}, traffic: {vehicle_density: 0.3, obstacles: 0.2}, weather: {preset: heavy_rain}, vehicle: {tyre_friction: 0.6}}
