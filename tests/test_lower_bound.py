"""Length lower bound: straight when the line is free, above it around an obstacle, below every
valid route, and the stencil stretch it divides by."""
import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene

from slpr_planner.lower_bound import STENCIL_STRETCH, length_lower_bound, stencil_steps
from slpr_planner.planners import get_planner, run_planner


@pytest.fixture(scope="module")
def environment(repo):
    return EngineEnvironment.from_scene(load_scene(repo / "configs/scenes/test-small.yaml"))


def _straight(task) -> float:
    return float(np.linalg.norm(np.subtract(task.target.point, task.start.point)))


def test_stencil_stretch_is_the_worst_free_space_ratio():
    n, c = 31, 15
    index = np.arange(n ** 3).reshape(n, n, n)
    rows, cols, weights = [], [], []
    for step in stencil_steps():
        src = tuple(slice(max(0, -d), n - max(0, d)) for d in step)
        dst = tuple(slice(max(0, d), n - max(0, -d)) for d in step)
        rows.append(index[src].ravel())
        cols.append(index[dst].ravel())
        weights.append(np.full(rows[-1].size, np.linalg.norm(step)))
    graph = coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(n ** 3, n ** 3)).tocsr()
    distance = dijkstra(graph, directed=False, indices=index[c, c, c])
    offsets = np.indices((n, n, n)).reshape(3, -1).T - c
    euclid = np.linalg.norm(offsets, axis=1)
    ratio = distance[euclid > 0] / euclid[euclid > 0]
    assert ratio.max() <= STENCIL_STRETCH
    assert ratio.max() == pytest.approx(STENCIL_STRETCH, abs=1e-3)


def test_free_line_gives_the_straight_distance(environment):
    task = environment.scene.task("free-short")
    assert length_lower_bound(environment, task) == pytest.approx(_straight(task), abs=1e-9)


def test_obstacle_on_the_line_raises_the_bound(repo):
    # pipe-1 of the default scene: its straight line runs through the casing (test-small's block
    # is too small against 19 mm cells for the bound's shrunken obstacles to cut the line)
    environment = EngineEnvironment.from_scene(load_scene(repo / "configs/scenes/engine-default.yaml"))
    task = environment.scene.task("pipe-1")
    assert length_lower_bound(environment, task) > _straight(task) + 20.0


@pytest.mark.parametrize("method, options", [("straight", {}),
                                             ("bsrrt", {"iterations": 300}),
                                             ("qpso", {"iterations": 300})])
def test_no_valid_route_is_shorter(environment, method, options):
    for task in environment.scene.tasks[:2]:
        route = run_planner(get_planner(method, **options), task, environment)
        if route.success:
            assert route.metrics.length >= length_lower_bound(environment, task) - 1e-6
