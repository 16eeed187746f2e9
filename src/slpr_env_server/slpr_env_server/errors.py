"""Errors a user can cause with a scene file or an obstacle update."""

from __future__ import annotations


class SceneError(ValueError):
    """A scene file, scenario or obstacle update is invalid.

    ``str()`` names the file (or source), the key path and the reason, e.g.
    ``configs/scenes/x.yaml: obstacles[3].box.size: must be three positive numbers, got [0, 1, 2]``.
    """

    def __init__(self, source: str, key: str, reason: str):
        self.source = source
        self.key = key
        self.reason = reason
        location = f"{source}: {key}" if key else source
        super().__init__(f"{location}: {reason}")
