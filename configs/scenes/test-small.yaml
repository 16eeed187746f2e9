# Small, fast scene for tests: a short straight annulus (casing 300 mm, nacelle 450 mm, z 0-400),
# two obstacles and a sealed cage of five plates around the target port of task "walled-in"
# (the cage's walls reach into the casing, so that task has no route: for planner failure tests).
name: test-small
units: mm
layout:
  z: [0.0, 400.0]
  casing: [300.0]
  nacelle: [450.0]
obstacles:
  - id: block
    box: {center: [0.0, 360.0, 200.0], size: [80.0, 100.0, 60.0]}   # across task around-block (theta = 90 deg), room to bend round at 2 D
  - id: post
    cylinder: {center: [0.0, -350.0, 200.0], axis: [0.0, -1.0, 0.0], radius: 25.0, height: 120.0}
    attractive: true
  - id: cage-lid
    box: {center: [-417.5, 0.0, 200.0], size: [15.0, 150.0, 150.0]}
  - id: cage-left
    box: {center: [-352.5, 67.5, 200.0], size: [145.0, 15.0, 150.0]}
  - id: cage-right
    box: {center: [-352.5, -67.5, 200.0], size: [145.0, 15.0, 150.0]}
  - id: cage-front
    box: {center: [-352.5, 0.0, 132.5], size: [145.0, 150.0, 15.0]}
  - id: cage-back
    box: {center: [-352.5, 0.0, 267.5], size: [145.0, 150.0, 15.0]}
rules:
  - {name: clearance, target: obstacles, kind: repulsive, gain: -1.0, gap: 5.0}
  - {name: boundary, target: layout, kind: repulsive, gain: -1.0, gap: 2.0}
  - {name: pipe-spacing, target: pipes, kind: repulsive, gain: -1.0, gap: 5.0}
  - {name: hug-casing, target: casing, kind: attractive, gain: 0.2, d_min: 0.0, d_max: 80.0}
  - {name: hug-accessories, target: attractive, kind: attractive, gain: 0.2, d_min: 0.0, d_max: 50.0}
  # A tight annulus: the planner tests route round the block at half a diameter (tests/test_validity.py
  # and the engine scenes hold the 2 D default).
  - {name: bend-radius, kind: bend-radius, diameters: 0.5}
tasks:
  - id: free-short
    diameter: 19.0
    start: {point: [360.0, 0.0, 40.0], direction: [0.0, 0.0, 1.0]}
    target: {point: [360.0, 0.0, 340.0], direction: [0.0, 0.0, -1.0]}
  - id: around-block
    diameter: 19.0
    start: {point: [0.0, 360.0, 20.0], direction: [0.0, 0.0, 1.0]}
    target: {point: [0.0, 360.0, 380.0], direction: [0.0, 0.0, -1.0]}
  - id: walled-in
    diameter: 19.0
    start: {point: [254.56, -254.56, 60.0], direction: [0.0, 0.0, 1.0]}
    target: {point: [-330.0, 0.0, 200.0], direction: [-1.0, 0.0, 0.0]}
scenarios:
  - id: blocked
    task: free-short
    add: [{id: wall, box: {center: [360.0, 0.0, 200.0], size: [60.0, 120.0, 20.0]}}]
  - id: moved-block
    task: around-block
    modify: [{id: block, box: {center: [-20.0, 380.0, 220.0], size: [80.0, 80.0, 60.0]}}]
    remove: [post]
