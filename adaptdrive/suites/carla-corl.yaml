# CARLA CoRL2017 after the paper / Dosovitskiy et al. 2017: Town01 seen, Town02 unseen;
# training weathers 1, 3, 6, 8 (ClearNoon, WetNoon, HardRainNoon, ClearSunset),
# test weathers 4, 14 (WetCloudyNoon, SoftRainSunset); straight, one-turn and navigation routes,
# with and without dynamic traffic (20 vehicles + 50 pedestrians, as in CoRL2017's Town01 setting).
name: carla-corl
backend: carla
description: CoRL2017-style split for the CARLA backend (needs a CARLA 0.9.x server).
defaults:
  horizon: 1000
seen:
  - {name: t1-straight-w1,      map: {town: Town01}, route: {kind: straight}, weather: {preset: ClearNoon}}
  - {name: t1-turn-w3,          map: {town: Town01}, route: {kind: left}, weather: {preset: WetNoon}}
  - {name: t1-nav-w6,           map: {town: Town01}, route: {kind: navigation}, weather: {preset: HardRainNoon}}
  - {name: t1-nav-dyn-w8,       map: {town: Town01}, route: {kind: navigation}, traffic: {vehicles: 20, pedestrians: 50}, weather: {preset: ClearSunset}}
  - {name: t1-turn-dyn-w1,      map: {town: Town01}, route: {kind: right}, traffic: {vehicles: 20, pedestrians: 50}, weather: {preset: ClearNoon}}
  - {name: t1-straight-dyn-w6,  map: {town: Town01}, route: {kind: straight}, traffic: {vehicles: 20, pedestrians: 50}, weather: {preset: HardRainNoon}}
unseen:
  - {name: t2-straight-w4,      map: {town: Town02}, route: {kind: straight}, weather: {preset: WetCloudyNoon}}
  - {name: t2-turn-w14,         map: {town: Town02}, route: {kind: left}, weather: {preset: SoftRainSunset}}
  - {name: t2-nav-w4,           map: {town: Town02}, route: {kind: navigation}, weather: {preset: WetCloudyNoon}}
  - {name: t2-nav-dyn-w14,      map: {town: Town02}, route: {kind: navigation}, traffic: {vehicles: 15, pedestrians: 50}, weather: {preset: SoftRainSunset}}
