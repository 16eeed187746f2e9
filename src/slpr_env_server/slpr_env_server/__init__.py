"""SLPR engine environment model: scene files, cylindrical octree, rule framework, potential tables."""

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.errors import SceneError
from slpr_env_server.layout_space import LayoutSpace, to_cartesian, to_cylindrical
from slpr_env_server.potential_table import PotentialTable
from slpr_env_server.scene import ObstacleSpec, Scene, TaskSpec, load_scene

__all__ = [
    "EngineEnvironment",
    "LayoutSpace",
    "ObstacleSpec",
    "PotentialTable",
    "Scene",
    "SceneError",
    "TaskSpec",
    "load_scene",
    "to_cartesian",
    "to_cylindrical",
]
