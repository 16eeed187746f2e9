"""The env_server's journal without ROS: replay gives the same state and version, never an old version."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from slpr_env_server.changes import Change, apply_change
from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.errors import SceneError
from slpr_env_server.journal import Journal
from slpr_env_server.scene import ObstacleSpec, load_scene

SCENE = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "test-small.yaml"


def box(obstacle_id: str, z: float) -> ObstacleSpec:
    return ObstacleSpec.model_validate({"id": obstacle_id, "box": {"center": [-280.0, -250.0, z],
                                                                   "size": [20.0, 20.0, 20.0]}})


def served(scene_path: Path, state_dir: Path) -> tuple[EngineEnvironment, Journal]:
    environment = EngineEnvironment.from_scene(load_scene(scene_path))
    journal = Journal(state_dir)
    journal.replay(environment)
    return environment, journal


def accept(environment: EngineEnvironment, journal: Journal, change: Change) -> None:
    apply_change(environment, change)
    journal.record(change, environment.version, environment)
    journal.sync()


def test_replay_restores_state_and_version_and_never_reuses_one(tmp_path):
    scene = tmp_path / "scene.yaml"
    shutil.copy(SCENE, scene)
    env, journal = served(scene, tmp_path / "state")
    accept(env, journal, Change("ADD", "a", obstacle=box("a", 100.0)))
    accept(env, journal, Change("ADD", "b", obstacle=box("b", 200.0)))
    accept(env, journal, Change("MODIFY", "a", obstacle=box("a", 150.0)))
    accept(env, journal, Change("REMOVE", "b"))
    centreline = np.array([[-300.0, -200.0, 100.0], [-300.0, -200.0, 300.0]])
    accept(env, journal, Change("ADD", "pipe:x", pipe=(centreline, 19.0)))
    journal.close()
    with (tmp_path / "state" / "journal.jsonl").open("a") as torn:
        torn.write('{"kind": "change", "vers')  # killed mid-write

    again, journal = served(scene, tmp_path / "state")
    assert again.version == env.version == 5
    assert again.obstacle_ids() == env.obstacle_ids() and again.pipe_ids() == ["pipe:x"]
    assert np.array_equal(again.obstacle_mesh("a").vertices, env.obstacle_mesh("a").vertices)
    assert np.array_equal(again.table(19.0).data, env.table(19.0).data)
    journal.close()

    # The scene file changed: the state is not the journaled one, so it gets a version of its own.
    scene.write_text(scene.read_text() + "\n# edited\n")
    changed, journal = served(scene, tmp_path / "state")
    assert changed.version == 6 and "a" in changed.obstacle_ids()
    journal.close()
    restarted, journal = served(scene, tmp_path / "state")
    assert restarted.version == 6  # and the next start agrees
    journal.close()


def test_a_journal_of_another_scene_is_refused(tmp_path):
    env, journal = served(SCENE, tmp_path / "state")
    journal.close()
    other = tmp_path / "other.yaml"
    other.write_text(SCENE.read_text().replace("name: test-small", "name: other-scene"))
    with pytest.raises(SceneError, match="state_dir"):
        served(other, tmp_path / "state")
