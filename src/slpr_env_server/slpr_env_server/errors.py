"""Errors a user can cause with a scene file or an obstacle update."""

from __future__ import annotations


class SceneError(ValueError):
    """A scene file, scenario or obstacle update is invalid.

    ``str()`` names the file (or source), the object by the name the user knows it by (``subject``:
    its id, and a mesh or STEP obstacle's file), the key path and the reason, e.g.
    ``configs/scenes/x.yaml: obstacle 'ecu' at obstacles[3].box.size: must be three positive numbers, got [0, 1, 2]``.
    """

    def __init__(self, source: str, key: str, reason: str, subject: str = ""):
        self.source = source
        self.key = key
        self.reason = reason
        self.subject = subject
        where = f"{subject} at {key}" if subject and key else subject or key
        location = f"{source}: {where}" if where else source
        super().__init__(f"{location}: {reason}")
