"""The env_server's answers paired with the planners' pipe updates they answer.

Every ObstacleUpdate gets one EnvironmentEvent, which names the update by its source and stamp
and, when it was accepted, gives the version it made. A planner hears the other planners' pipe
updates on the topic the env_server reads, so with both it knows each version's change before the
state that holds it arrives, and its mirror can follow the env_server version by version
(`EnvironmentMirror.advance`). In a two-planner layout of the default engine that state came
100-180 ms after each registration (building, sending and reading the 120 kB obstacle set and
1.2 MB of tables), and a planner whose own pipe came after the other's had to wait for it.

Only a planner's updates are paired (a source and a stamp name one update); a version whose change
no update tells (a user's obstacle, a scenario) is left to the state.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

from slpr_msgs.msg import EnvironmentEvent, ObstacleUpdate

from slpr_planner.messages import stamp_ns

KEEP_UPDATES = 1000  # unanswered updates kept; older ones are dropped (an answer this planner never heard)


@dataclass(frozen=True)
class AcceptedUpdate:
    """One version's change: the update the env_server accepted as it, and the answer's stamp (ns)."""

    version: int
    update: ObstacleUpdate
    answered_ns: int


class UpdateAnswers:
    """Pairs heard updates with their answers; `accepted(version)` is that version's update, once both are in."""

    def __init__(self) -> None:
        self._heard: OrderedDict[tuple[str, int], ObstacleUpdate] = OrderedDict()  # unanswered, by (source, stamp)
        self._unheard: dict[tuple[str, int], EnvironmentEvent] = {}  # accepted answers to updates not heard yet
        self._versions: dict[int, AcceptedUpdate] = {}

    def heard(self, update: ObstacleUpdate) -> None:
        """A planner's update, as sent (its own, or another's heard on the topic)."""
        key = (update.source, stamp_ns(update.header.stamp))
        if not update.source or not key[1]:
            return
        event = self._unheard.pop(key, None)
        if event is not None:
            self._pair(event, update)
            return
        self._heard[key] = update
        while len(self._heard) > KEEP_UPDATES:
            self._heard.popitem(last=False)

    def answered(self, event: EnvironmentEvent) -> None:
        """The env_server's answer to one update."""
        key = (event.source, stamp_ns(event.update_stamp))
        if not event.source or not key[1]:
            return
        update = self._heard.pop(key, None)
        if not event.accepted:
            return
        if update is None:
            self._unheard[key] = event
        else:
            self._pair(event, update)

    def _pair(self, event: EnvironmentEvent, update: ObstacleUpdate) -> None:
        version = int(event.version)
        self._versions[version] = AcceptedUpdate(version, update, stamp_ns(event.header.stamp))

    def accepted(self, version: int) -> AcceptedUpdate | None:
        """The update accepted as `version`, when its answer and the update have both been heard."""
        return self._versions.get(version)

    def forget(self, version: int) -> None:
        """Drop what a state of `version` holds already."""
        self._versions = {v: a for v, a in self._versions.items() if v > version}
        self._unheard = {k: e for k, e in self._unheard.items() if int(e.version) > version}
