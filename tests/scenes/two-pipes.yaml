# Two-pipe layout for the node tests: an annulus of casing 300, nacelle 500, z 0-400 (room on both
# sides of axial for a detour). crossing's straight line runs through axial's straight route at
# (375, 0, 200); the default order routes axial (longer) first, so crossing must keep the pipes gap
# from it.
name: two-pipes
units: mm
layout:
  z: [0.0, 400.0]
  casing: [300.0]
  nacelle: [500.0]
obstacles:
  - id: block
    box: {center: [0.0, 360.0, 200.0], size: [120.0, 100.0, 80.0]}
rules:
  - {name: clearance, target: obstacles, kind: repulsive, gain: -1.0, gap: 5.0}
  - {name: boundary, target: layout, kind: repulsive, gain: -1.0, gap: 2.0}
  - {name: pipe-spacing, target: pipes, kind: repulsive, gain: -1.0, gap: 5.0}
  - {name: hug-casing, target: casing, kind: attractive, gain: 0.2, d_min: 0.0, d_max: 80.0}
tasks:
  - id: axial
    diameter: 19.0
    start: {point: [375.0, 0.0, 20.0], direction: [0.0, 0.0, 1.0]}
    target: {point: [375.0, 0.0, 380.0], direction: [0.0, 0.0, -1.0]}
  - id: crossing
    diameter: 19.0
    start: {point: [375.0, -170.0, 200.0], direction: [0.0, 1.0, 0.0]}
    target: {point: [375.0, 170.0, 200.0], direction: [0.0, -1.0, 0.0]}
