"""Every planner meets every rule on the small scene, checked here on the real geometry."""
from pathlib import Path

import numpy as np
import pytest

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner.exact_check import mesh_signed_distance
from slpr_planner.planners import get_planner, run_planner

SCENE = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "test-small.yaml"
SETTINGS = {
    "slpr": {"episodes": 600, "seed": 0},
    "sac": {"episodes": 300, "seed": 0},
    "bsrrt": {"iterations": 400, "seed": 0},
    "qpso": {"iterations": 200, "seed": 0},
    "ompl-rrtstar": {"budget_s": 1.0, "seed": 0},
    "ompl-bitstar": {"budget_s": 1.0, "seed": 0},
    "ompl-informed": {"budget_s": 1.0, "seed": 0},
    "bent": {},
}


@pytest.fixture(scope="module")
def environment():
    return EngineEnvironment.from_scene(load_scene(SCENE))


@pytest.mark.parametrize("method", sorted(SETTINGS))
def test_every_planner_meets_the_rules(environment, method):
    # sac learns only the short free task in a test's budget; the others go round the block
    task = environment.scene.task("free-short" if method == "sac" else "around-block")
    route = run_planner(get_planner(method, **SETTINGS[method]), task, environment)
    assert route.success, route.message
    rules = environment.manufacturing(task)
    curve = route.curve
    s = np.linspace(0.0, curve.length(), 1200)
    points = curve.evaluate(curve.arc_length_parameters(s))
    # gaps, measured here: 5 mm to every obstacle mesh, 2 mm to the casing and nacelle
    for mesh in environment.obstacle_meshes().values():
        assert (mesh_signed_distance(points, mesh.vertices, mesh.faces) - 9.5).min() >= 5.0 - 1e-6
    rho = np.hypot(points[:, 0], points[:, 1])
    assert rho.min() - 9.5 >= 300.0 + 2.0 - 1e-6 and 450.0 - rho.max() - 9.5 >= 2.0 - 1e-6
    # bends and straights, measured here
    kappa = curve.curvature(curve.arc_length_parameters(s))
    assert 1.0 / max(kappa.max(), 1e-12) >= rules.min_bend_radius_mm * (1 - 1e-6)
    for port, ahead in ((task.start, points[s <= rules.port_straight_mm]),
                        (task.target, points[s >= s[-1] - rules.port_straight_mm])):
        off_axis = np.linalg.norm(np.cross(ahead - np.asarray(port.point), port.direction), axis=1)
        assert off_axis.max() < 0.05
