"""The Rerun recording holds the scene entities, read back with rerun.chunk.RrdReader."""

from pathlib import Path

import numpy as np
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


def _straight_route(environment, task):
    """A straight centreline port to port, judged like any method's route (through the block for around-block)."""
    from slpr_planner.evaluation import judged_route
    from slpr_planner.nurbs import NurbsCurve

    curve = NurbsCurve(1, [0, 0, 1, 1], [task.start.point, task.target.point], [1, 1])
    return judged_route(environment, task, curve, "straight")


def _values(chunks, suffix: str) -> list:
    """Every value of the chunks' component columns ending in suffix, rows flattened."""
    return [value for chunk in chunks for batch in [chunk.to_record_batch()]
            for name in batch.schema.names if name.endswith(suffix)
            for row in batch.column(name).to_pylist() for value in row or []]


def test_planner_recording_explains_itself(tmp_path):
    """What the planner node writes (open_recording, log_scene, log_route per route at env_version):
    a default blueprint opening on the 3D engine view and env_version, a static scene, one tube per
    pipe in its own colour, red marks where a route breaks a rule."""
    from slpr_env_server.recording import open_recording
    from slpr_planner.recording import log_route

    environment = EngineEnvironment.from_scene(load_scene(SMALL))
    path = tmp_path / "planner.rrd"
    rec = open_recording("slpr_planner", path)
    log_scene(rec, environment)
    rec.set_time("env_version", sequence=environment.version)
    routes = [_straight_route(environment, task) for task in environment.scene.tasks]
    for route in routes:
        log_route(rec, route, environment)
    rec.flush()
    rec.disconnect()

    reader = RrdReader(path)
    (blueprint_store,) = reader.blueprints()
    parts = list(reader.stream(store=blueprint_store))
    time_panel = [c for c in parts if str(c.entity_path) == "/time_panel"]
    assert _values(time_panel, "TimePanelBlueprint:timeline") == ["env_version"]
    names = set(_values([c for c in parts if str(c.entity_path).startswith("/view/")], "ViewBlueprint:display_name"))
    assert "Engine" in names and "free-short: return" in names and "walled-in: length (mm)" in names

    chunks = list(reader.stream())
    static = {str(c.entity_path) for c in chunks if c.is_static}
    tasks = [t.id for t in environment.scene.tasks]
    assert {"/engine/casing", "/engine/nacelle", "/legend"} <= static
    assert {f"/engine/ports/{t}" for t in tasks} | {f"/engine/labels/{t}" for t in tasks} <= static
    assert "/engine/obstacles/block" not in static  # obstacles change with env_version

    tubes = {str(c.entity_path): _values([c], "LineStrips3D:colors")[0] for c in chunks
             if str(c.entity_path).endswith("/tube")}
    assert sorted(tubes) == sorted(f"/routes/{t}/straight/tube" for t in tasks)
    assert len(set(tubes.values())) == len(tasks)
    labels = {str(c.entity_path) for c in chunks if any("labels" in n for n in c.to_record_batch().schema.names)}
    assert labels == {f"/engine/labels/{t}" for t in tasks} | {f"/routes/{t}/straight/closest" for t in tasks}
    blocked = next(r for r in routes if r.task == "around-block")
    assert not blocked.success
    marks = {str(c.entity_path) for c in chunks if str(c.entity_path).endswith("/violations") and not c.is_empty
             and any(n.endswith("Points3D:positions") for n in c.to_record_batch().schema.names)}
    assert "/routes/around-block/straight/violations" in marks


def test_the_reserved_port_straights_are_drawn_and_a_release_clears_them(tmp_path):
    """engine/reserved holds one tube per reserved port (straight and lead-in), labelled with its
    task, at each environment version; after a release the next version holds none of them."""
    from slpr_env_server.recording import log_environment_version

    environment = EngineEnvironment.from_scene(load_scene(SMALL), reserve_port_straights=True)
    tasks = environment.reserved_tasks()
    assert tasks
    path = tmp_path / "reserved.rrd"
    rec = rr.RecordingStream("slpr-test")
    rec.save(path)
    log_scene(rec, environment, training=False)
    environment.release_port_straights(tasks)
    log_environment_version(rec, environment, [], version=1)
    rec.flush()
    rec.disconnect()

    chunks = [chunk for chunk in RrdReader(path).stream() if str(chunk.entity_path) == "/engine/reserved"]
    labels = _values(chunks, "LineStrips3D:labels")
    assert sorted(labels) == sorted(task for task in tasks for _ in range(2))  # both ports of each, once
    strips = _values(chunks, "LineStrips3D:strips")
    assert len(strips) == 2 * len(tasks)
    first = environment.scene.task(tasks[0])
    np.testing.assert_allclose(strips[0][0], first.start.point, atol=1e-3)  # from the port along its axis
    assert any(name.startswith("Clear") for chunk in chunks for name in chunk.to_record_batch().schema.names)
