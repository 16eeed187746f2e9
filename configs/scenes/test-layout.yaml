# Small scene for layout tests: a straight annulus (casing 300, nacelle 480, z 0-800) with one box
# at theta = 90 deg and three pipes near theta = 0. axial runs along z; crossing's straight line
# cuts through axial's straight route, so whichever is routed second must go around the first;
# short-stub lies 10 mm beside axial's straight route with no room to move, so axial (routed first
# by the default order) blocks it and must be ripped up and re-routed around it.
name: test-layout
units: mm
layout:
  z: [0.0, 800.0]
  casing: [300.0]
  nacelle: [480.0]
obstacles:
  - id: block
    box: {center: [0.0, 400.0, 300.0], size: [120.0, 100.0, 80.0]}
rules:
  - {name: clearance, target: obstacles, kind: repulsive, gain: -1.0, gap: 5.0}
  - {name: boundary, target: layout, kind: repulsive, gain: -1.0, gap: 2.0}
  - {name: pipe-spacing, target: pipes, kind: repulsive, gain: -1.0, gap: 5.0}
  - {name: hug-casing, target: casing, kind: attractive, gain: 0.2, d_min: 0.0, d_max: 80.0}
tasks:
  - id: axial
    diameter: 19.0
    start: {point: [390.0, 0.0, 30.0], direction: [0.0, 0.0, 1.0]}
    target: {point: [390.0, 0.0, 770.0], direction: [0.0, 0.0, -1.0]}
  - id: crossing
    diameter: 19.0
    start: {point: [390.0, -200.0, 600.0], direction: [0.0, 1.0, 0.0]}
    target: {point: [390.0, 200.0, 600.0], direction: [0.0, -1.0, 0.0]}
  - id: short-stub
    diameter: 19.0
    start: {point: [390.0, 10.0, 300.0], direction: [0.0, 0.0, 1.0]}
    target: {point: [390.0, 10.0, 440.0], direction: [0.0, 0.0, -1.0]}
