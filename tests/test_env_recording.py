"""The Rerun recording holds the scene entities, read back with rerun.chunk.RrdReader."""

from pathlib import Path

import rerun as rr
from rerun.chunk import RrdReader

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.recording import log_potential_table, log_removed_obstacle, log_scene
from slpr_env_server.scene import load_scene

SMALL = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "test-small.yaml"


def test_recording_contains_scene_entities(tmp_path):
    environment = EngineEnvironment.from_scene(load_scene(SMALL))
    path = tmp_path / "scene.rrd"
    rec = rr.RecordingStream("slpr-test")
    rec.save(path)
    log_scene(rec, environment, octree=True)
    log_potential_table(rec, environment.table(19.0))
    environment.remove_obstacle("post")
    log_removed_obstacle(rec, environment, "post")
    log_potential_table(rec, environment.table(19.0))
    rec.flush()
    rec.disconnect()

    chunks = list(RrdReader(path).stream())
    entities = {str(chunk.entity_path) for chunk in chunks}
    expected = {"/engine/casing", "/engine/nacelle", "/engine/potential"}
    expected |= {f"/engine/obstacles/{o.id}" for o in environment.scene.obstacles}
    expected |= {f"/engine/ports/{t.id}" for t in environment.scene.tasks}
    expected |= {"/engine/octree/block"}
    assert expected <= entities
    timelines = {name for chunk in chunks if str(chunk.entity_path) == "/engine/potential" for name in chunk.timeline_names}
    assert "env_version" in timelines
