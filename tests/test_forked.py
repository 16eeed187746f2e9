"""A function in a forked child (slpr_planner/forked.py), and slpr's geometric starts polished in
one beside the plan: real processes, a real scene, the real polish."""

import logging
import os
import time
from pathlib import Path

import numpy as np
import pytest

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import load_scene
from slpr_planner import polish as polish_module
from slpr_planner.forked import ForkedCall
from slpr_planner.routing_service import RoutingService
from slpr_planner.validity import check_route

SCENES = Path(__file__).resolve().parents[1] / "configs" / "scenes"


def test_the_child_computes_on_the_parents_memory_as_it_was_at_the_fork():
    data = np.arange(1000.0)
    with ForkedCall(lambda: (os.getpid(), float(data.sum()))) as call:
        data[:] = 0.0  # after the fork: the child's copy keeps the old values
        pid, total = call.result()
    assert pid != os.getpid() and total == pytest.approx(499500.0)


@pytest.mark.parametrize("function, why", [
    (lambda: 1 / 0, "ZeroDivisionError"),
    (lambda: os._exit(3), "exit code 3"),
])
def test_a_child_that_raises_or_dies_gives_none_and_says_why(function, why, caplog):
    with caplog.at_level(logging.WARNING, logger="slpr_planner.forked"):
        assert ForkedCall(function).result() is None
    assert why in caplog.text


def test_a_child_that_does_not_answer_in_time_is_killed():
    call = ForkedCall(time.sleep, 60.0, timeout_s=0.3)
    process = call._process
    started = time.perf_counter()
    assert call.result() is None
    assert time.perf_counter() - started < 5.0 and not process.is_alive()


def test_a_call_not_waited_for_is_killed_when_closed():
    with ForkedCall(time.sleep, 60.0) as call:
        process = call._process
        assert process.is_alive()
    assert not process.is_alive() and process.exitcode is not None


def test_slpr_polishes_its_geometric_starts_in_a_child_unless_other_planners_share_the_cores(tmp_path, monkeypatch,
                                                                                              caplog):
    small = EngineEnvironment.from_scene(load_scene(SCENES / "test-small.yaml"))
    task = small.scene.task("around-block")
    calls = tmp_path / "polish-calls"
    real = polish_module.polish_route

    def recorded(*args, shorter_than=None, **kwargs):  # each polish's process, in whichever it runs
        with calls.open("a") as out:
            out.write(f"{os.getpid()}\n")
        return real(*args, shorter_than=shorter_than, **kwargs)

    monkeypatch.setattr(polish_module, "polish_route", recorded)
    service = RoutingService(small, method="slpr", episodes=64, seed=3)
    with caplog.at_level(logging.WARNING, logger="slpr_planner.forked"):
        alone = service.route(task)
    assert "forked call failed" not in caplog.text  # the child's routes were used, not computed again here
    assert alone.success and check_route(small, task, alone.curve).valid
    pids = calls.read_text().split()
    assert pids.count(str(os.getpid())) >= 1  # the proposal's start, polished here
    assert len([p for p in pids if p != str(os.getpid())]) == 2  # the grid's and the line's, in a child

    calls.unlink()
    service.cores_shared = True  # the node's layout queue names another planner
    shared = service.route(task)
    assert shared.success and check_route(small, task, shared.curve).valid
    assert set(calls.read_text().split()) == {str(os.getpid())}  # all polished here
