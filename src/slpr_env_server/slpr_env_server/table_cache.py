"""On-disk cache of potential tables, so a new process does not rebuild the tables of a scene.

What is stored per table is its EC fields (``ComponentField`` per obstacle and pipe, about
0.4 MB for the default scene): computing them is nearly all of a build (0.3 s of 0.32 s for
the default scene's 19 mm table on 2 cores); the rest of a table is derived from them by the
same constructor as a build (``PotentialTable(..., fields=...)``), so a loaded table equals a
built one array for array and is updated incrementally in the same way.

A file is used only for an environment whose key it carries. The key (sha256) covers everything
a table is computed from:
- the scene content the tables read: the layout space and the rules (as validated);
- the external components in summation order, each by content: an obstacle's mesh (vertices,
  faces) and its sampled surface, a routed pipe's centreline and diameter; so the scene's meshes
  as loaded, scenario changes and registered pipes are all in it (the version counter is not:
  two environments with the same components have the same tables). Not a layout's reserved port
  straights (`cached_components`): their fields are a few short segments' and are computed on
  loading, so one file serves every set of reserved tasks;
- the pipe diameter, the cell size, the surface sample spacing, the octree depth, the ray range;
- the code: the source of this package and the numpy / scipy / trimesh versions, so a change to
  how a table is computed never meets an old file. Not the ROS node and its bookkeeping
  (`ADAPTER_MODULES`): they compute no table, and a change to them would make every saved
  engine model's tables stale.
A file with another key (another scene, state or version of the code) is ignored, as is a file
that cannot be read; nothing is ever used on a near match.

Files are ``table-<diameter>mm-<key>.npz`` and written atomically (a temporary file in the same
folder, then ``os.replace``), so concurrent ``slpr`` processes sharing one cache folder never
read half a file. ``default_directory`` is the per-user folder the command line uses.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import tempfile
import zipfile
from collections.abc import Iterable
from importlib.metadata import version as package_version
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from slpr_env_server.components import ExternalComponent
from slpr_env_server.obstacles import Obstacle
from slpr_env_server.pipes import RoutedPipe
from slpr_env_server.potential_table import ComponentField, PotentialTable

if TYPE_CHECKING:
    from slpr_env_server.environment import EngineEnvironment

FORMAT = 1  # bump when the file layout changes
CACHE_DIR_VARIABLE = "SLPR_CACHE_DIR"  # slpr's cache folder; the tables live in its tables/
DISABLE_VARIABLE = "SLPR_NO_TABLE_CACHE"  # set to anything but "" or "0": no default cache
_FIELD_ARRAYS = ("cells", "potential", "repulsive", "slack")
# the env_server node, its messages, journal, layout queue, recording and DDS set-up: no table
ADAPTER_MODULES = frozenset({"node.py", "node_main.py", "messages.py", "journal.py", "layout_queue.py",
                             "recording.py", "discovery.py"})


def default_directory() -> Path | None:
    """The per-user table cache: ``$SLPR_CACHE_DIR/tables``, else ``$XDG_CACHE_HOME/slpr/tables``,
    else ``~/.cache/slpr/tables``; None when ``$SLPR_NO_TABLE_CACHE`` is set."""
    if os.environ.get(DISABLE_VARIABLE, "") not in ("", "0"):
        return None
    root = os.environ.get(CACHE_DIR_VARIABLE)
    if root:
        return Path(root) / "tables"
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "slpr" / "tables"


@functools.cache
def _code_fingerprint() -> bytes:
    """Digest of this package's source (its ADAPTER_MODULES aside) and of the numerical libraries'
    versions."""
    digest = hashlib.sha256()
    for path in sorted(Path(__file__).parent.glob("*.py")):
        if path.name in ADAPTER_MODULES:
            continue
        digest.update(path.name.encode() + b"\0" + path.read_bytes())
    for name in ("numpy", "scipy", "trimesh"):
        digest.update(f"{name}=={package_version(name)}".encode())
    return digest.digest()


class _Key:
    """sha256 over labelled, length-prefixed parts (so no two sequences of parts collide)."""

    def __init__(self) -> None:
        self.digest = hashlib.sha256()

    def add(self, label: str, data: bytes | str | float | int | np.ndarray) -> None:
        if isinstance(data, np.ndarray):
            array = np.ascontiguousarray(data)
            data = f"{array.dtype.str}{array.shape}".encode() + array.tobytes()
        elif isinstance(data, (float, int)):
            data = repr(data).encode()
        elif isinstance(data, str):
            data = data.encode()
        self.digest.update(f"{label}:{len(data)}:".encode() + data)


def _add_component(key: _Key, component: ExternalComponent) -> None:
    key.add("component", f"{component.kind}:{component.id}:{component.attractive}")
    if isinstance(component, Obstacle):
        key.add("mesh.vertices", np.asarray(component.mesh.vertices, dtype=float))
        key.add("mesh.faces", np.asarray(component.mesh.faces))
        key.add("surface", component.points)
        key.add("distance_error", component.distance_error)
    elif isinstance(component, RoutedPipe):
        key.add("centerline", np.asarray(component.centerline, dtype=float))
        key.add("diameter", component.diameter)
    else:  # a new kind of EC must say here what its field depends on
        raise TypeError(f"no table-cache key for a {type(component).__name__} component")


def cached_components(environment: EngineEnvironment) -> list[ExternalComponent]:
    """The ECs whose fields a table file holds, in summation order: all but reserved port straights."""
    return [component for component in environment.components() if component.kind != "straights"]


def table_key(environment: EngineEnvironment, diameter: float) -> str:
    """Hex key of the table of ``diameter`` mm in the environment's current state (see above)."""
    diameter = float(diameter)
    key = _Key()
    key.add("format", FORMAT)
    key.add("code", _code_fingerprint())
    scene = environment.scene
    key.add("layout", scene.layout.model_dump_json())
    key.add("rules", json.dumps([rule.model_dump(mode="json") for rule in scene.rules]))
    key.add("diameter", diameter)
    key.add("cell_size", float(environment.cell_size or diameter))
    key.add("sample_spacing", float(environment.sample_spacing))
    key.add("max_depth", int(environment.max_depth))
    key.add("ray_range", float(environment.ray_range))
    for component in cached_components(environment):
        _add_component(key, component)
    return key.digest.hexdigest()


def table_path(directory: str | Path, diameter: float, key: str) -> Path:
    return Path(directory) / f"table-{float(diameter)!r}mm-{key}.npz"


def write_table(directory: str | Path, key: str, table: PotentialTable, ids: list[str]) -> Path:
    """Write the table's EC fields of the components ids (`cached_components`) under key into
    directory (created if missing), atomically."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    kept = set(ids)
    fields = {i: f for i, f in table.component_fields().items() if i in kept}
    arrays: dict[str, np.ndarray] = {"key": np.array(key), "diameter": np.array(table.diameter),
                                     "ids": np.array(list(fields), dtype=str)}
    for i, field in enumerate(fields.values()):
        arrays |= {f"{name}_{i}": getattr(field, name) for name in _FIELD_ARRAYS}
    path = table_path(directory, table.diameter, key)
    handle, temporary = tempfile.mkstemp(dir=directory, prefix=".table-", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as file:
            np.savez(file, **arrays)
        os.replace(temporary, path)
    except BaseException:
        os.unlink(temporary)
        raise
    return path


def read_fields(path: str | Path, key: str, component_ids: list[str]) -> dict[str, ComponentField] | None:
    """The EC fields stored in path if it carries key and the components' ids in this order;
    None for any other file, a missing one or one that cannot be read."""
    try:
        with np.load(path, allow_pickle=False) as data:
            if str(data["key"]) != key or data["ids"].tolist() != component_ids:
                return None
            return {component_id: ComponentField(*(data[f"{name}_{i}"] for name in _FIELD_ARRAYS))
                    for i, component_id in enumerate(component_ids)}
    except (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile):
        return None


def cached_diameters(directory: str | Path) -> list[float]:
    """The pipe diameters (mm) that directory holds table files of, for any key."""
    diameters = set()
    for path in Path(directory).glob("table-*mm-*.npz"):
        try:
            diameters.add(float(path.name[len("table-"):path.name.rindex("mm-")]))
        except ValueError:
            continue
    return sorted(diameters)


def read_tables(directory: str | Path, environment: EngineEnvironment,
                diameters: Iterable[float] | None = None) -> dict[float, dict[str, ComponentField]]:
    """EC fields by diameter of the files in directory whose key is the environment's (only the
    given diameters, if any)."""
    wanted = cached_diameters(directory) if diameters is None else sorted({float(d) for d in diameters})
    ids = [component.id for component in cached_components(environment)]
    found = {}
    for diameter in wanted:
        key = table_key(environment, diameter)
        fields = read_fields(table_path(directory, diameter, key), key, ids)
        if fields is not None:
            found[diameter] = fields
    return found
