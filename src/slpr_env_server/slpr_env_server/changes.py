"""One design change (ADD, MODIFY or REMOVE of an obstacle or a registered pipe) and the one function
that applies it to an environment.

The env_server applies each received ObstacleUpdate with `apply_change`, its journal replays the
same changes with it after a restart, and the planner's mirror applies the differences between two
published states with it: the add/modify/remove dispatch exists once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slpr_env_server.environment import EngineEnvironment
from slpr_env_server.scene import ObstacleSpec

OPERATIONS = ("ADD", "MODIFY", "REMOVE")


@dataclass(frozen=True)
class Change:
    """What to change: `obstacle` for an obstacle, `pipe` (centreline (N,3) mm, outer diameter mm) for a
    registered pipe, neither for REMOVE (which removes the obstacle or pipe of that id)."""

    operation: str
    id: str
    obstacle: ObstacleSpec | None = None
    pipe: tuple[np.ndarray, float] | None = None


def apply_change(environment: EngineEnvironment, change: Change) -> None:
    """Apply one change (one version); SceneError, and nothing changed, when it cannot be applied."""
    env = environment
    if change.operation == "REMOVE":
        if change.id in env.pipe_ids():
            env.remove_pipe(change.id)
        else:
            env.remove_obstacle(change.id)
    elif change.pipe is not None:
        centerline, diameter = change.pipe
        (env.add_pipe if change.operation == "ADD" else env.modify_pipe)(change.id, centerline, diameter)
    else:
        (env.add_obstacle if change.operation == "ADD" else env.modify_obstacle)(change.obstacle)
