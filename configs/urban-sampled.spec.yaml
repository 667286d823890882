# The urban suite's second unseen distribution ("sampled"), drawn by
#     adaptdrive tasks sample configs/urban-sampled.spec.yaml
# from ranges that lie outside the seen tasks' (benchmarks/paper.py adapts on it next to the
# hand-picked unseen tasks). The seen tasks use the block strings SS, SC, SX, CS, ST and random
# 2-block maps, tyre friction 0.8 and up, traffic 0.05-0.1 and stock vehicles or one changed value
# (engine 900, brake 150 or mass 1300); here: other 3-block strings, friction 0.45-0.7, traffic
# 0.15-0.3, a heavier car with another engine and steering, bad weather. The drawn tasks are pasted
# into adaptdrive/suites/urban.yaml (group `sampled`) after the IDM reference driver finished them
# (`adaptdrive tasks check urban --tasks sampled-000,...`).
extends: urban
seed: 2026
base:
  horizon: 650
  map: {lane_num: 2, lane_width: 3.5}
  route: {kind: any}
sampled:
  count: 12
  ranges:
    map.blocks: {choice: ["SCS", "SXS", "STC", "CXS", "CrS", "TCS", "XSC", "SCT"]}
    map.seed: [100, 999]
    traffic.vehicle_density: [0.15, 0.3]
    vehicle.tyre_friction: [0.55, 0.75]
    vehicle.mass: [1400, 1800]
    vehicle.engine_force: [700, 1100]
    vehicle.max_steering: [40, 60]
    weather.preset: {choice: ["fog", "night", "rain", "dusk"]}
