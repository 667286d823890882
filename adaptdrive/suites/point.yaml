# A seconds-fast suite for the dependency-free `point` backend (tests, smoke runs, learning checks).
# The target is hidden: route kind and map seed place it, so the policy must adapt per task.
name: point
backend: point
description: Point-car navigation to hidden, task-dependent targets (not a driving simulator).
defaults: {horizon: 60, route: {length: 15}}
seen:
  - {name: p-left-0,  map: {seed: 0}, route: {kind: left}}
  - {name: p-left-1,  map: {seed: 1}, route: {kind: left}}
  - {name: p-right-0, map: {seed: 2}, route: {kind: right}}
  - {name: p-right-1, map: {seed: 3}, route: {kind: right}}
  - {name: p-straight-0, map: {seed: 4}, route: {kind: straight}}
  - {name: p-any-0,   map: {seed: 5}, route: {kind: any}}
unseen:
  - {name: p-left-u,  map: {seed: 10}, route: {kind: left}, vehicle: {tyre_friction: 0.6}}
  - {name: p-right-u, map: {seed: 11}, route: {kind: right}, vehicle: {engine_force: 600}}
  - {name: p-any-u,   map: {seed: 12}, route: {kind: any}, weather: {preset: fog}}
