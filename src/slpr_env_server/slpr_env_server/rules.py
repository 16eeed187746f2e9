"""The unified rule framework (Eq. 7-10): each rule is a potential field over one kind of target.

Distances are clearances between the pipe wall and the EC: c = d(axis point, EC) - diameter/2.
A repulsive field is ``gain`` where c < gap (Eq. 7); an attractive one is
gain * (d_max - c) / (d_max - d_min) for d_min <= c <= d_max (Eq. 8); fields superpose (Eq. 10).

Targets come in two families: EC targets (obstacles, one obstacle, attractive obstacles, routed
pipes) pick ECs, each picked EC contributing its own field; boundary targets (casing, nacelle,
layout) are analytic surfaces of the layout space. A new kind of target is one small class
registered in ``parse_target``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slpr_env_server.components import ExternalComponent
from slpr_env_server.layout_space import BoundaryDistances, LayoutSpace
from slpr_env_server.pipes import PIPE_KINDS
from slpr_env_server.scene import RuleSpec


class ComponentTarget:
    """Selects the ECs a rule applies to."""

    def selects(self, component: ExternalComponent) -> bool:
        raise NotImplementedError


class AllObstacles(ComponentTarget):
    def selects(self, component):
        return component.kind == "obstacle"


@dataclass(frozen=True)
class OneObstacle(ComponentTarget):
    obstacle_id: str

    def selects(self, component):
        return component.kind == "obstacle" and component.id == self.obstacle_id


class AttractiveObstacles(ComponentTarget):
    def selects(self, component):
        return component.kind == "obstacle" and component.attractive


class RoutedPipes(ComponentTarget):
    def selects(self, component):
        return component.kind in PIPE_KINDS  # routed pipes and reserved port straights


class BoundaryTarget:
    """An analytic surface of the layout space; ``distance`` is signed (negative outside)."""

    def distance(self, distances: BoundaryDistances) -> np.ndarray:
        raise NotImplementedError


class Casing(BoundaryTarget):
    def distance(self, distances):
        return distances.casing


class Nacelle(BoundaryTarget):
    def distance(self, distances):
        return distances.nacelle


class LayoutBoundary(BoundaryTarget):
    """Casing, nacelle and both z end planes together: the nearest of them counts."""

    def distance(self, distances):
        return distances.layout


def parse_target(text: str) -> ComponentTarget | BoundaryTarget:
    """Target string of a scene rule -> target object (the scene schema validated the spelling)."""
    if text.startswith("obstacle:"):
        return OneObstacle(text.split(":", 1)[1])
    return {
        "obstacles": AllObstacles,
        "attractive": AttractiveObstacles,
        "pipes": RoutedPipes,
        "casing": Casing,
        "nacelle": Nacelle,
        "layout": LayoutBoundary,
    }[text]()


class Rule:
    """One scene rule made executable: its target and its field as a function of clearance."""

    def __init__(self, spec: RuleSpec):
        self.spec = spec
        self.target = parse_target(spec.target)
        self.repulsive = spec.kind == "repulsive"

    @property
    def on_boundary(self) -> bool:
        return isinstance(self.target, BoundaryTarget)

    def reach(self, diameter: float) -> float:
        """Axis-to-EC distance (mm) beyond which the field is zero for a pipe of ``diameter``."""
        return self.spec.reach + 0.5 * diameter

    def field(self, clearance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Clearance (mm, any shape) -> (potential, in_repulsive_zone) of the same shape."""
        s = self.spec
        if self.repulsive:
            zone = clearance < s.gap
            return np.where(zone, s.gain, 0.0), zone
        zone = (clearance >= s.d_min) & (clearance <= s.d_max)
        return np.where(zone, s.gain * (s.d_max - clearance) / (s.d_max - s.d_min), 0.0), np.zeros_like(zone)


class RuleSet:
    """All rules of a scene, evaluated for one pipe diameter."""

    def __init__(self, specs: list[RuleSpec], layout: LayoutSpace, diameter: float):
        self.rules = [Rule(spec) for spec in specs if spec.is_field]  # manufacturing rules are no fields
        self.layout = layout
        self.diameter = float(diameter)
        self.boundary_rules = [r for r in self.rules if r.on_boundary]
        self.component_rules = [r for r in self.rules if not r.on_boundary]
        boundary_gains = [r.spec.gain for r in self.boundary_rules if r.repulsive]
        any_gains = [r.spec.gain for r in self.rules if r.repulsive]
        # "Outside the layout space -> the boundary's repulsive value" (or the strongest repulsion if no boundary rule).
        self.outside_value = float(sum(boundary_gains)) if boundary_gains else float(min(any_gains, default=-1.0))

    def rules_for(self, component: ExternalComponent) -> list[Rule]:
        return [r for r in self.component_rules if r.target.selects(component)]

    def component_reach(self, component: ExternalComponent) -> float:
        """Distance (mm) from the EC beyond which none of its rules act (0 if no rule selects it)."""
        return max((r.reach(self.diameter) for r in self.rules_for(component)), default=0.0)

    def component_field(self, component: ExternalComponent, distance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """EC distance (N,) mm -> (potential (N,), repulsive (N,) bool) of all rules selecting the EC, summed in rule order."""
        clearance = distance - 0.5 * self.diameter
        total = np.zeros(len(distance))
        repulsive = np.zeros(len(distance), dtype=bool)
        for rule in self.rules_for(component):
            value, zone = rule.field(clearance)
            total += value
            repulsive |= zone
        return total, repulsive

    def component_slack(self, component: ExternalComponent, distance: np.ndarray) -> np.ndarray:
        """EC distance (N,) mm -> (N,) mm by which the tightest repulsive rule selecting the EC is
        kept (clearance - gap; negative: broken; inf when no repulsive rule selects it)."""
        clearance = distance - 0.5 * self.diameter
        slack = np.full(len(distance), np.inf)
        for rule in self.rules_for(component):
            if rule.repulsive:
                slack = np.minimum(slack, clearance - rule.spec.gap)
        return slack

    def boundary_field(self, distances: BoundaryDistances) -> tuple[np.ndarray, np.ndarray]:
        """Analytic boundary potential at the points of ``distances`` -> (potential (N,), repulsive (N,) bool)."""
        total = np.zeros(np.shape(distances.z))
        repulsive = np.zeros(np.shape(distances.z), dtype=bool)
        for rule in self.boundary_rules:
            value, zone = rule.field(rule.target.distance(distances) - 0.5 * self.diameter)
            total += value
            repulsive |= zone
        return total, repulsive
