# The embedded default (MetaDrive). Seen tasks: meta-training. Unseen tasks: test-time adaptation.
# As in the paper's split, unseen tasks differ from seen ones in map, traffic density, weather
# and vehicle, and (so that adaptation matters) in ways the first observations do not reveal:
# tyre friction, engine/brake force and mass, traffic behaviour, visibility.
# Every task is feasible: MetaDrive's IDM reference driver completes it within its horizon
# (`adaptdrive tasks check urban --episodes 10`); slow tasks have a longer horizon than the default.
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
  # horizon 300 -> 450: the IDM reference driver needs 319 steps here (at 300 it was truncated at 89% route
  # completion in 10 of 10 episodes); 450 = 1.4x the IDM's time, conditions unchanged.
  - {name: seen-random2-dusk,    map: {num_blocks: 2, seed: 6}, route: {kind: any}, traffic: {vehicle_density: 0.1}, weather: {preset: dusk}, horizon: 450}
  - {name: seen-straight-wet,    map: {blocks: "SS", seed: 7}, route: {kind: straight}, traffic: {vehicle_density: 0.1, obstacles: 0.1}, weather: {preset: wet}, vehicle: {mass: 1300}}
unseen:
  # horizon 300 -> 500: on ice the IDM driver needs 349 steps (at 300: truncated at 81% in 10 of 10
  # episodes); 500 = 1.4x, ice, fog and traffic unchanged.
  - {name: unseen-ice-fog,       map: {blocks: "SC", seed: 11}, route: {kind: any}, traffic: {vehicle_density: 0.15}, weather: {preset: fog}, vehicle: {tyre_friction: 0.45}, horizon: 500}
  - {name: unseen-heavy-night,   map: {blocks: "SX", seed: 12}, route: {kind: any}, traffic: {vehicle_density: 0.2, behaviour: aggressive}, weather: {preset: night}, vehicle: {engine_force: 500, mass: 1800}}
  # map seed 13 -> 24, horizon 300 -> 550. Seed 13 (blocks XrS) was infeasible twice over: truncated at 76% at
  # 300 steps, and with a longer horizon the IDM driver hits a car after changing lanes on the on-ramp block
  # at step 322 (81%), also with the stock vehicle, 100 or 130 brake or a dry road (it got through only with
  # 40 deg steering or another density: a near miss), so a horizon alone cannot fix it. Seed 24 (blocks CrT: curve, on-ramp,
  # T-junction, 3 traffic cars) keeps the twitchy vehicle, rain and density: the IDM arrives in 380 steps,
  # and also at densities 0.2/0.25 and with 50 deg steering or 100 brake; 550 = 1.4x its time.
  - {name: unseen-twitchy-rain,  map: {num_blocks: 3, seed: 24}, route: {kind: any}, traffic: {vehicle_density: 0.15}, weather: {preset: rain}, vehicle: {max_steering: 60, brake_force: 80}, horizon: 550}
  - {name: unseen-dense-clear,   map: {blocks: "CT", seed: 14}, route: {kind: any}, traffic: {vehicle_density: 0.3, obstacles: 0.2}, weather: {preset: heavy_rain}, vehicle: {tyre_friction: 0.6}}
# Validation: for choosing hyperparameters (a test-time step size, a trust region) on tasks that belong to
# neither evaluated group; never meta-trained on, never in the claims. The same kinds as above (a curve map,
# a cross map, a random map, a straight), light-to-moderate traffic, one adverse weather (rain), one non-stock
# vehicle, on map seeds no other task uses (31-34); `tasks check --episodes 1`: the IDM driver arrives on all 4.
validation:
  # horizon 300 -> 425: the IDM reference driver needs 303 steps here (at 300: truncated at 94% route completion);
  # 425 = 1.4x its time.
  - {name: validation-curve-cloudy,  map: {blocks: "CS", seed: 31}, route: {kind: any}, traffic: {vehicle_density: 0.1}, weather: {preset: cloudy}, horizon: 425}
  - {name: validation-cross-rain,    map: {blocks: "SX", seed: 32}, route: {kind: any}, traffic: {vehicle_density: 0.1}, weather: {preset: rain}}
  # horizon 300 -> 550: the heavy underpowered car needs 382 steps with the IDM driver (at 300: truncated at 73%);
  # 550 = 1.4x its time.
  - {name: validation-random2-heavy, map: {num_blocks: 2, seed: 33}, route: {kind: any}, traffic: {vehicle_density: 0.05}, weather: {preset: clear}, vehicle: {engine_force: 650, mass: 1500}, horizon: 550}
  - {name: validation-straight-clear, map: {blocks: "SS", seed: 34}, route: {kind: straight}, traffic: {vehicle_density: 0.15}, weather: {preset: clear}}
# Sampled: a second unseen distribution, drawn by `adaptdrive tasks sample configs/urban-sampled.spec.yaml`
# (seed 2026) from ranges outside the seen ones: 3-block strings no other task uses, tyre friction 0.55-0.75,
# traffic 0.15-0.3, mass 1400-1800 kg with engine force 700-1100 and steering 40-60 deg, fog/night/rain/dusk.
# Of the 12 draws the IDM reference driver finished 7 in 3 of 3 episodes (`adaptdrive tasks check` on the
# spec's output, --episodes 3; the others ended in collisions at the junction or off road); these are the
# first 4 of those 7, in draw order. Three of the four are STC maps: the feasibility filter narrows the draw.
sampled:
  - {name: sampled-002, map: {blocks: STC, seed: 196}, route: {kind: any}, traffic: {vehicle_density: 0.2019}, weather: {preset: night}, vehicle: {engine_force: 982.0, max_steering: 49.0, tyre_friction: 0.6075, mass: 1517.0}, horizon: 650}
  - {name: sampled-004, map: {blocks: STC, seed: 479}, route: {kind: any}, traffic: {vehicle_density: 0.1879}, weather: {preset: night}, vehicle: {engine_force: 920.0, max_steering: 49.0, tyre_friction: 0.6223, mass: 1583.0}, horizon: 650}
  - {name: sampled-006, map: {blocks: STC, seed: 208}, route: {kind: any}, traffic: {vehicle_density: 0.2947}, weather: {preset: dusk}, vehicle: {engine_force: 872.0, max_steering: 57.0, tyre_friction: 0.6175, mass: 1563.0}, horizon: 650}
  - {name: sampled-008, map: {blocks: SXS, seed: 151}, route: {kind: any}, traffic: {vehicle_density: 0.1767}, weather: {preset: night}, vehicle: {engine_force: 872.0, max_steering: 58.0, tyre_friction: 0.6921, mass: 1589.0}, horizon: 650}
