"""Scene loading and validation: the default scene, and every user mistake as a clear SceneError."""

from pathlib import Path

import numpy as np
import pytest
import yaml

from slpr_env_server.errors import SceneError
from slpr_env_server.scene import load_scene

SCENES = Path(__file__).resolve().parents[1] / "configs" / "scenes"
DEFAULT = SCENES / "engine-default.yaml"
SMALL = SCENES / "test-small.yaml"


def test_default_scene_matches_the_paper_setup():
    scene = load_scene(DEFAULT)
    layout = scene.layout.space()
    z = np.linspace(*scene.layout.z, 3001)
    assert layout.casing_radius(z).min() == pytest.approx(418.75)
    assert scene.layout.nacelle == [800.0]
    assert len(scene.obstacles) == 11
    assert sum(o.mesh is not None for o in scene.obstacles) >= 3
    assert sum(o.attractive for o in scene.obstacles) >= 2
    assert sorted(t.diameter for t in scene.tasks) == [19.0] * 10 + [27.0] * 3
    assert {s.id: s.task for s in scene.scenarios} == {"new-obstacle": "pipe-9", "modified-obstacle": "pipe-9"}
    assert np.linalg.norm(scene.task("pipe-1").start.direction) == pytest.approx(1.0)


def test_unknown_task_and_scenario_are_scene_errors():
    scene = load_scene(SMALL)
    with pytest.raises(SceneError, match="no task 'nope'"):
        scene.task("nope")
    with pytest.raises(SceneError, match="no scenario 'nope'"):
        scene.scenario("nope")


def _write(tmp_path: Path, edit) -> Path:
    raw = yaml.safe_load(SMALL.read_text())
    edit(raw)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def _set(keys, value):
    def edit(raw):
        node = raw
        for key in keys[:-1]:
            node = node[key]
        node[keys[-1]] = value

    return edit


def _delete(keys):
    def edit(raw):
        node = raw
        for key in keys[:-1]:
            node = node[key]
        del node[keys[-1]]

    return edit


CASES = {
    "unknown key": (_set(["obstacles", 0, "colour"], "red"), "obstacle 'block' at obstacles[0].colour: unknown key"),
    "degenerate box": (_set(["obstacles", 0, "box", "size"], [0, 1, 2]), "obstacle 'block' at obstacles[0].box.size: must be three positive numbers"),
    "missing field": (_delete(["tasks", 1, "diameter"]), "task 'around-block' at tasks[1].diameter: Field required"),
    "non-positive diameter": (_set(["tasks", 0, "diameter"], -19.0), "task 'free-short' at tasks[0].diameter: must be a positive number"),
    "nan": (_set(["obstacles", 1, "cylinder", "radius"], float("nan")), "obstacle 'post' at obstacles[1].cylinder.radius: Input should be a finite number"),
    "two geometries": (_set(["obstacles", 0, "sphere"], {"center": [0, 360, 200], "radius": 5}), "obstacle 'block' at obstacles[0]: needs exactly one of"),
    "missing mesh": (_set(["obstacles", 0], {"id": "x", "mesh": "meshes/none.stl"}), "obstacle 'x' (meshes/none.stl) at obstacles[0].mesh: mesh file not found"),
    "casing above nacelle": (_set(["layout", "casing"], [300.0, 0.5]), "layout: casing must lie below the nacelle"),
    "duplicate obstacle": (_set(["obstacles", 1, "id"], "block"), "obstacle 'block' at obstacles[1].id: duplicate id 'block'"),
    "duplicate task": (_set(["tasks", 1, "id"], "free-short"), "task 'free-short' at tasks[1].id: duplicate id 'free-short'"),
    "port in obstacle": (_set(["tasks", 0, "start", "point"], [0.0, 360.0, 200.0]), "task 'free-short' at tasks[0].start.point: port point [0.0, 360.0, 200.0] is inside obstacle 'block'"),
    "port outside": (_set(["tasks", 0, "target", "point"], [100.0, 0.0, 200.0]), "task 'free-short' at tasks[0].target.point: port point [100.0, 0.0, 200.0] is outside the layout space"),
    "stub outside": (
        _set(["tasks", 0, "target"], {"point": [420.0, 0.0, 200.0], "direction": [1.0, 0.0, 0.0]}),
        "task 'free-short' at tasks[0].target.point: port stub at two diameters [458.0, 0.0, 200.0] is outside the layout space",
    ),
    "zero direction": (_set(["tasks", 0, "start", "direction"], [0, 0, 0]), "task 'free-short' at tasks[0].start.direction: must be a non-zero direction"),
    "bad rule target": (_set(["rules", 0, "target"], "engines"), "rule 'clearance' at rules[0]: target must be obstacles"),
    "repulsive without gap": (_delete(["rules", 0, "gap"]), "rule 'clearance' at rules[0]: a repulsive rule takes gap"),
    "scenario adds a bad box": (
        _set(["scenarios", 0, "add", 0, "box", "size"], [1, -1, 1]),
        "scenario 'blocked', obstacle 'wall' at scenarios[0].add[0].box.size: must be three positive numbers",
    ),
    "rule on unknown obstacle": (_set(["rules", 0, "target"], "obstacle:nope"), "rule 'clearance' at rules[0].target: no obstacle 'nope'"),
    "scenario on unknown task": (_set(["scenarios", 0, "task"], "nope"), "scenario 'blocked' at scenarios[0].task: no task 'nope'"),
    "scenario removes unknown": (_set(["scenarios", 1, "remove"], ["nope"]), "scenario 'moved-block' at scenarios[1].remove[0]: no obstacle 'nope' to remove"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_schema_errors_name_file_key_and_reason(tmp_path, case):
    edit, expected = CASES[case]
    path = _write(tmp_path, edit)
    with pytest.raises(SceneError) as caught:
        load_scene(path)
    message = str(caught.value)
    assert message.startswith(f"{path}: "), message
    assert expected in message, message


def test_unreadable_files(tmp_path):
    with pytest.raises(SceneError, match="scene file not found"):
        load_scene(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n")
    with pytest.raises(SceneError, match="not valid YAML"):
        load_scene(bad)
    mesh = tmp_path / "broken.stl"
    mesh.write_text("this is no mesh")
    path = _write(tmp_path, _set(["obstacles", 0], {"id": "x", "mesh": str(mesh)}))
    with pytest.raises(SceneError, match=rf"obstacle 'x' \({mesh}\) at obstacles\[0\].mesh: "):
        load_scene(path)


def test_an_empty_mesh_is_named_by_obstacle_id_and_file(tmp_path):
    (tmp_path / "empty.stl").write_text("solid empty\nendsolid empty\n")
    path = _write(tmp_path, lambda raw: raw["obstacles"].append({"id": "fuel-pump", "mesh": "empty.stl"}))
    with pytest.raises(SceneError) as caught:
        load_scene(path)
    assert str(caught.value).startswith(f"{path}: obstacle 'fuel-pump' (empty.stl) at obstacles[7].mesh: "), caught.value


def test_a_scenario_removing_an_obstacle_twice_is_refused_at_load(tmp_path):
    path = _write(tmp_path, _set(["scenarios", 1, "remove"], ["post", "post"]))
    with pytest.raises(SceneError, match=r"scenario 'moved-block' at scenarios\[1\]\.remove\[1\]: no obstacle 'post' to remove"):
        load_scene(path)


def test_manufacturing_rules_default_and_are_overridden_by_scene_and_task(tmp_path):
    from slpr_env_server.manufacturing import manufacturing_rules

    scene = load_scene(SMALL)
    rules = manufacturing_rules(scene.rules, scene.task("free-short"))  # declares only bend-radius 0.5 D
    assert (rules.min_bend_radius_mm, rules.port_straight_mm, rules.bend_spacing_mm) == (9.5, 38.0, 19.0)
    default = manufacturing_rules([r for r in scene.rules if r.is_field], scene.task("free-short"))
    assert (default.min_bend_radius_mm, default.bend_radius_rule) == (38.0, "bend-radius")

    def edit(raw):
        raw["rules"].append({"name": "die", "kind": "bend-radius", "diameters": 3.0})
        raw["rules"].append({"name": "clamp", "kind": "port-straight", "diameters": 2.5})
        raw["tasks"][1]["min_bend_radius_d"] = 4.0

    scene = load_scene(_write(tmp_path, edit))
    free = manufacturing_rules(scene.rules, scene.task("free-short"))
    assert (free.min_bend_radius_mm, free.bend_radius_rule) == (57.0, "die")
    assert (free.port_straight_mm, free.port_straight_rule) == (47.5, "clamp")
    assert manufacturing_rules(scene.rules, scene.task("around-block")).min_bend_radius_mm == 76.0


@pytest.mark.parametrize("rule, reason", [
    ({"name": "r", "kind": "bend-radius"}, "takes diameters"),
    ({"name": "r", "kind": "bend-radius", "diameters": 2.0, "gain": -1.0}, "takes only name, kind and diameters"),
    ({"name": "r", "kind": "repulsive", "target": "obstacles", "gap": 5.0}, "takes a gain"),
    ({"name": "r", "kind": "repulsive", "target": "obstacles", "gain": -1.0, "gap": 5.0, "diameters": 1.0},
     "takes no diameters"),
])
def test_malformed_manufacturing_rules_are_refused(tmp_path, rule, reason):
    with pytest.raises(SceneError, match=reason):
        load_scene(_write(tmp_path, lambda raw: raw["rules"].append(rule)))


def test_two_clashing_ports_are_refused_at_load_naming_both_tasks(tmp_path):
    def edit(raw):
        raw["tasks"].append({"id": "neighbour", "diameter": 19.0,
                             "start": {"point": [0.0, 370.0, 40.0], "direction": [0.0, 0.0, 1.0]},  # 10 mm off
                             "target": {"point": [300.0, 250.0, 340.0], "direction": [0.0, 0.0, -1.0]}})

    with pytest.raises(SceneError, match=r"task 'neighbour' start port clashes with task 'around-block' start port.*"
                                         r"10\.0 mm apart.*need 24\.0 mm"):
        load_scene(_write(tmp_path, edit))
