"""The env_server's durable state: a journal of every accepted change, replayed on restart.

An append-only JSON-lines file (millimetres). Each start writes a `start` line (scene name, the
scene file's SHA-256, the version the server starts at); each accepted change a `change` line with
the version after it: obstacles as their exact mesh (vertices, faces), registered pipes as
centreline and diameter. A restarted env_server replays the changes on the scene with
`changes.apply_change`, so it holds the same obstacles and pipes at the same version, and goes on
counting from there: a version number is never given to two different environments. When the
state cannot be the journaled one (the scene file changed, or a change no longer applies), the
server starts at the next version instead, and says why.

Lines are flushed and fsync'ed once per applied batch (`sync`), so what an EnvironmentEvent
announced survives a crash of the process; a torn last line (killed mid-write) is cut off.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from slpr_env_server.changes import Change, apply_change
from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.errors import SceneError
from slpr_env_server.scene import ObstacleSpec

JOURNAL_FILE = "journal.jsonl"


def scene_sha256(environment: EngineEnvironment) -> str:
    path = environment.scene.path
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else ""


def change_to_json(change: Change, version: int, environment: EngineEnvironment) -> dict:
    """A journal line for `change` as the environment applied it (the obstacle's exact mesh)."""
    entry: dict = {"kind": "change", "version": int(version), "operation": change.operation, "id": change.id}
    if change.operation == "REMOVE":
        return entry
    if change.pipe is not None:
        centerline, diameter = change.pipe
        entry["pipe"] = {"centerline": np.asarray(centerline, dtype=float).tolist(), "diameter": float(diameter)}
    else:
        mesh = environment.obstacle_mesh(change.id)
        entry["obstacle"] = {"attractive": bool(change.obstacle.attractive),
                             "vertices": np.asarray(mesh.vertices, dtype=float).tolist(),
                             "faces": np.asarray(mesh.faces, dtype=np.int64).tolist()}
    return entry


def change_from_json(entry: dict) -> Change:
    """The Change of a journal line (KeyError/TypeError/ValueError when the line is malformed)."""
    operation, change_id = str(entry["operation"]), str(entry["id"])
    if "pipe" in entry:
        pipe = entry["pipe"]
        return Change(operation, change_id, pipe=(np.asarray(pipe["centerline"], dtype=float), float(pipe["diameter"])))
    if "obstacle" in entry:
        obstacle = entry["obstacle"]
        mesh = trimesh.Trimesh(np.asarray(obstacle["vertices"], dtype=float),
                               np.asarray(obstacle["faces"], dtype=np.int64), process=False)
        return Change(operation, change_id, obstacle=ObstacleSpec.from_trimesh(change_id, mesh,
                                                                               bool(obstacle["attractive"])))
    return Change(operation, change_id)


@dataclass
class Replay:
    """What a replay did: changes applied, the version the server starts at, and what went wrong."""

    applied: int = 0
    version: int = 0
    problems: list[str] = field(default_factory=list)


class Journal:
    """The journal file in `state_dir` (created if missing)."""

    def __init__(self, state_dir: str | Path) -> None:
        self.path = Path(state_dir) / JOURNAL_FILE
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = None

    def replay(self, environment: EngineEnvironment) -> Replay:
        """Apply every journaled change to a fresh environment (before any table is built: tables take
        the environment's version when built) and set its version; then open the journal for appending
        and record this start."""
        result = Replay()
        last_version, last_sha = 0, None
        for number, line in enumerate(self._complete_lines(), start=1):
            try:
                entry = json.loads(line)
            except json.JSONDecodeError:
                result.problems.append(f"{self.path}:{number}: not JSON, skipped")
                continue
            if entry.get("kind") == "start":
                if entry.get("scene") != environment.scene.name:
                    raise SceneError(str(self.path), "scene", f"the journal is of scene {entry.get('scene')!r}, "
                                     f"this server loaded {environment.scene.name!r}; give it another state_dir")
                last_sha = entry.get("scene_sha256")
            elif entry.get("kind") == "change":
                try:
                    apply_change(environment, change_from_json(entry))
                    result.applied += 1
                except (SceneError, KeyError, TypeError, ValueError) as error:
                    result.problems.append(f"{self.path}:{number}: {entry.get('operation')} {entry.get('id')!r} "
                                           f"no longer applies: {error}")
            last_version = max(last_version, int(entry.get("version", 0)))
        if last_sha is not None and last_sha != scene_sha256(environment):
            result.problems.append(f"the scene file {environment.scene.path} changed since the journal was written")
        start = last_version + 1 if result.problems else last_version
        environment.version = max(environment.version, start)  # versions never go back
        result.version = environment.version
        self._file = self.path.open("a")
        self._write({"kind": "start", "scene": environment.scene.name,
                     "scene_sha256": scene_sha256(environment), "version": environment.version})
        self.sync()
        return result

    def _complete_lines(self) -> list[str]:
        """The journal's lines; a torn last line (killed mid-write) is cut off the file, so that what
        is appended next starts on a line of its own."""
        if not self.path.is_file():
            return []
        data = self.path.read_bytes()
        complete = data[:data.rfind(b"\n") + 1]
        if len(complete) < len(data):
            with self.path.open("r+b") as journal:
                journal.truncate(len(complete))
        return complete.decode().splitlines()

    def record(self, change: Change, version: int, environment: EngineEnvironment) -> None:
        """Append an accepted change (call `sync` once per batch)."""
        self._write(change_to_json(change, version, environment))

    def sync(self) -> None:
        """Make every recorded line durable."""
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def _write(self, entry: dict) -> None:
        self._file.write(json.dumps(entry, separators=(",", ":")) + "\n")
