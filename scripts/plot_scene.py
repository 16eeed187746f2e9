"""Render a scene and its routes to a PNG (for docs; the interactive view is the .rrd in Rerun).

    .venv/bin/python scripts/plot_scene.py configs/scenes/engine-default.yaml results/demo/models docs/engine-default.png

Routes are read from every ROUTE_DIR/<task>/route.json (what the planner node saves).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from slpr_env_server.scene import load_scene
from slpr_planner.route import Route


def main(scene_path: str, route_dir: str, out: str) -> None:
    scene = load_scene(scene_path)
    layout = scene.layout.space()
    figure = Figure(figsize=(11, 6), dpi=110)
    FigureCanvasAgg(figure)
    ax = figure.add_subplot(projection="3d")
    z = np.linspace(layout.z_min, layout.z_max, 30)
    theta = np.linspace(0.0, 2.0 * np.pi, 60)
    zz, tt = np.meshgrid(z, theta)
    rr = layout.casing_radius(zz)
    ax.plot_wireframe(rr * np.cos(tt), rr * np.sin(tt), zz, color="0.75", linewidth=0.3)
    for obstacle in scene.obstacles:
        mesh = scene.obstacle_mesh(obstacle.id)
        color = "tab:green" if obstacle.attractive else "tab:red"
        ax.plot_trisurf(*mesh.vertices.T, triangles=mesh.faces, color=color, alpha=0.6, linewidth=0)
    for route_file in sorted(Path(route_dir).glob("*/route.json")):
        route = Route.from_json(route_file)
        if route.curve is None:
            continue
        axis = route.curve.sample_by_arc_length(5.0)
        ax.plot(*axis.T, linewidth=2.0, label=route.task)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title(f"{scene.name}: casing, obstacles (red; green = attractive) and routes")
    ax.set_box_aspect((1, 1, 1.2))
    ax.view_init(elev=18, azim=-60)
    ax.legend(loc="upper left", fontsize=7, ncol=2)
    figure.tight_layout()
    figure.savefig(out)
    print(out)


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    main(*sys.argv[1:])
