"""Generate the STL obstacle meshes of configs/scenes/engine-default.yaml (run once; outputs are committed).

The meshes sit in the engine frame (mm) on the default casing rho_c(z) = 418.75 + 0.15 z - 1e-4 z^2,
each sunk 10 mm into the casing so that no gap is left under it.

    .venv/bin/python scripts/make_default_meshes.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

OUT = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "meshes"
CASING = (418.75, 0.15, -1e-4)
SINK = 10.0  # mm below the casing surface


def casing_radius(z: float) -> float:
    return CASING[0] + CASING[1] * z + CASING[2] * z * z


def radial_frame(z: float, theta_deg: float, rho: float) -> np.ndarray:
    """4x4 transform: local x = tangential, y = axial (+z), z = radial outward, origin at (z, theta, rho)."""
    t = np.radians(theta_deg)
    radial = np.array([np.cos(t), np.sin(t), 0.0])
    tangential = np.array([-np.sin(t), np.cos(t), 0.0])
    frame = np.eye(4)
    frame[:3, 0], frame[:3, 1], frame[:3, 2] = tangential, [0.0, 0.0, 1.0], radial
    frame[:3, 3] = rho * radial + [0.0, 0.0, z]
    return frame


def fuel_pump() -> trimesh.Trimesh:
    """Radial pump body (r 55, 130 tall) with a mounting flange and a side motor box, on the casing at z=400, theta=30."""
    base = casing_radius(400.0) - SINK
    body = trimesh.creation.cylinder(radius=55.0, height=130.0, sections=64)
    body.apply_translation([0, 0, 65.0])
    flange = trimesh.creation.cylinder(radius=75.0, height=16.0, sections=64)
    flange.apply_translation([0, 0, 8.0])
    motor = trimesh.creation.box(extents=[70.0, 60.0, 60.0])
    motor.apply_translation([85.0, 0.0, 70.0])
    pump = trimesh.boolean.union([body, flange, motor], engine="manifold")
    pump.apply_transform(radial_frame(400.0, 30.0, base))
    return pump


def oil_tank() -> trimesh.Trimesh:
    """Axial capsule tank (r 65, 330 long) standing off the casing at z 850-1180, theta=120."""
    tank = trimesh.creation.capsule(height=200.0, radius=65.0, count=[32, 32])  # along local z
    tank.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))  # local z -> local -y
    strap = trimesh.creation.box(extents=[60.0, 40.0, 80.0])
    strap.apply_translation([0.0, 0.0, -50.0])
    tank = trimesh.boolean.union([tank, strap], engine="manifold")
    tank.apply_translation([0.0, 0.0, 75.0 + SINK])
    tank.apply_transform(radial_frame(1015.0, 120.0, casing_radius(1015.0) - SINK))
    return tank


def gearbox() -> trimesh.Trimesh:
    """Accessory gearbox: rounded block 240 (axial) x 170 (tangential) x 100 (radial) at z=1200, theta=-100."""
    outline = trimesh.path.polygons.Polygon(
        [(-85, -120), (85, -120), (85, 120), (-85, 120)]
    ).buffer(-25).buffer(25)
    block = trimesh.creation.extrude_polygon(outline, height=100.0)
    boss = trimesh.creation.cylinder(radius=30.0, height=40.0, sections=48)
    boss.apply_translation([0.0, 60.0, 120.0])
    box = trimesh.boolean.union([block, boss], engine="manifold")
    box.apply_transform(radial_frame(1200.0, -100.0, casing_radius(1200.0) - SINK))
    return box


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    for name, make in {"fuel_pump": fuel_pump, "oil_tank": oil_tank, "gearbox": gearbox}.items():
        mesh = make()
        assert mesh.is_watertight, name
        mesh.export(OUT / f"{name}.stl")
        print(f"{name}.stl: {len(mesh.faces)} faces, volume {mesh.volume / 1e6:.2f} l, bounds {mesh.bounds.round(1).tolist()}")


if __name__ == "__main__":
    main()
