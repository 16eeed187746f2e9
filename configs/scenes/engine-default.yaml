# Default engine scene (Section 5.1 of the paper); schema and layout described in docs/scene.md.
# Casing rho_c(z) = 418.75 + 0.15 z - 1e-4 z^2 (a gentle bulge, 418.75 mm at both ends, 475 mm at z = 750),
# nacelle 800 mm, z in [0, 1500]. 11 obstacles sit on the casing (meshes from scripts/make_default_meshes.py).
# Tasks: pipe-2/4 short unobstructed, pipe-1/3 long around the annulus, pipe-5/6/7 obstacle avoidance
# (straight line crosses the fuel pump / oil tank / ECU), pipe-8/9/10 narrow passages (fuel pump | bracket,
# fuel filter | harness clamp, gearbox | hydraulic pump); pipe-11..13 are 27 mm pipes for bent vs free-form.
# Target directions are outward: the pipe arrives along -direction.
name: engine-default
units: mm
layout:
  z: [0.0, 1500.0]
  casing: [418.75, 0.15, -0.0001]
  nacelle: [800.0]
obstacles:
- {id: fuel-pump, mesh: meshes/fuel_pump.stl}
- {id: oil-tank, mesh: meshes/oil_tank.stl, attractive: true}
- {id: gearbox, mesh: meshes/gearbox.stl}
- id: fuel-filter
  cylinder:
    center: [458.78, -264.87, 700]
    axis: [0.866025, -0.5, 0.0]
    radius: 40
    height: 130
- id: ecu
  box:
    center: [-407.03, -235.0, 250]
    size: [60, 140, 180]
    rotation_deg: [0.0, 0.0, -150]
  attractive: true
- id: oil-cooler
  box:
    center: [-483.54, -85.26, 1050]
    size: [70, 200, 150]
    rotation_deg: [0.0, 0.0, -170]
- id: igniter-box
  box:
    center: [-39.57, 452.27, 150]
    size: [50, 100, 120]
    rotation_deg: [0.0, 0.0, 95]
- id: bracket
  box:
    center: [284.96, 456.04, 400]
    size: [170, 24, 200]
    rotation_deg: [0.0, 0.0, 58]
- id: valve
  sphere:
    center: [-509.77, 136.59, 600]
    radius: 40
- id: harness-clamp
  box:
    center: [361.32, -401.29, 760]
    size: [150, 24, 160]
    rotation_deg: [0.0, 0.0, -48]
- id: hydraulic-pump
  cylinder:
    center: [-328.03, -377.35, 1250]
    axis: [-0.656059, -0.75471, 0.0]
    radius: 50
    height: 120
rules:
- {name: clearance, target: obstacles, kind: repulsive, gain: -1.0, gap: 5.0}
- {name: boundary, target: layout, kind: repulsive, gain: -1.0, gap: 2.0}
- {name: pipe-spacing, target: pipes, kind: repulsive, gain: -1.0, gap: 5.0}
- {name: hug-casing, target: casing, kind: attractive, gain: 0.2, d_min: 0.0, d_max: 80.0}
- {name: hug-accessories, target: attractive, kind: attractive, gain: 0.2, d_min: 0.0, d_max: 50.0}
tasks:
- id: pipe-1
  diameter: 19.0
  start:
    point: [451.34, -164.28, 120]
    direction: &id001 [0.0, 0.0, 1.0]
  target:
    point: [-84.66, 480.1, 1320]
    direction: &id002 [0.0, 0.0, -1.0]
- id: pipe-2
  diameter: 19.0
  start:
    point: [133.65, 498.79, 560]
    direction: *id001
  target:
    point: [89.91, 509.88, 900]
    direction: *id002
- id: pipe-3
  diameter: 19.0
  start:
    point: [-374.6, 314.32, 150]
    direction: [-0.642788, -0.766044, 0.0]
  target:
    point: [375.17, 314.81, 1300]
    direction: *id002
- id: pipe-4
  diameter: 19.0
  start:
    point: [496.86, 180.84, 1000]
    direction: [0.939693, 0.34202, 0.0]
  target:
    point: [432.47, 229.95, 1300]
    direction: *id002
- id: pipe-5
  diameter: 19.0
  start:
    point: [428.68, 247.5, 100]
    direction: *id001
  target:
    point: [447.21, 258.19, 700]
    direction: *id002
- id: pipe-6
  diameter: 19.0
  start:
    point: [-44.73, 511.29, 1010]
    direction: [-0.996195, -0.087156, 0.0]
  target:
    point: [-420.42, 294.38, 1010]
    direction: [0.573576, 0.819152, 0.0]
- id: pipe-7
  diameter: 19.0
  start:
    point: [-420.02, -242.5, 20]
    direction: *id001
  target:
    point: [-436.57, -252.05, 600]
    direction: *id002
- id: pipe-8
  diameter: 19.0
  start:
    point: [326.51, 362.62, 230]
    direction: *id001
  target:
    point: [342.67, 380.57, 580]
    direction: *id002
- id: pipe-9
  diameter: 19.0
  start:
    point: [392.79, -329.59, 600]
    direction: *id001
  target:
    point: [392.3, -329.18, 920]
    direction: *id002
- id: pipe-10
  diameter: 19.0
  start:
    point: [-251.37, -435.39, 1100]
    direction: *id001
  target:
    point: [-220.7, -415.08, 1420]
    direction: *id002
- id: pipe-11
  diameter: 27.0
  start:
    point: [482.75, 0.0, 100]
    direction: *id001
  target:
    point: [257.38, 445.79, 1200]
    direction: *id002
- id: pipe-12
  diameter: 27.0
  start:
    point: [-88.52, -502.01, 300]
    direction: [-0.984808, 0.173648, 0.0]
  target:
    point: [-480.34, 84.7, 1400]
    direction: *id002
- id: pipe-13
  diameter: 27.0
  start:
    point: [244.5, -423.49, 150]
    direction: *id001
  target:
    point: [487.7, -177.51, 1150]
    direction: [-0.34202, -0.939693, 0.0]
scenarios:
- id: new-obstacle
  task: pipe-9
  add:
  - id: bracket-new
    box:
      center: [402.17, -337.46, 760]
      size: [120, 60, 24]
      rotation_deg: [0.0, 0.0, -40]
- id: modified-obstacle
  task: pipe-9
  modify:
  - id: fuel-filter
    cylinder:
      center: [476.70, -253.47, 720]
      axis: [0.882948, -0.469472, 0.0]
      radius: 45
      height: 150
