"""Manufacturing rules of a pipe: what a tube shop needs besides clearance.

Tube benders need a centreline bend radius of about two diameters (below it mandrel and
wiper-die tooling, below one diameter not at all; SAE AS33611), a straight length at each end
for the fitting and the bender's clamp, and on a bent pipe a straight between two bends for the
clamp to grip. Each is a scene rule in diameters of the pipe; a scene that does not declare one
gets the default below, and a task may override the bend radius (``min_bend_radius_d``).
"""

from __future__ import annotations

from dataclasses import dataclass

DEFAULT_DIAMETERS = {"bend-radius": 2.0, "port-straight": 2.0, "bend-spacing": 1.0}


@dataclass(frozen=True)
class ManufacturingRules:
    """The manufacturing rules of one task, resolved to millimetres; names are the scene's."""

    min_bend_radius_mm: float
    port_straight_mm: float
    bend_spacing_mm: float
    bend_radius_rule: str = "bend-radius"
    port_straight_rule: str = "port-straight"
    bend_spacing_rule: str = "bend-spacing"


def manufacturing_rules(rules, task) -> ManufacturingRules:
    """Resolve a scene's rule specs (RuleSpec list) for a task (id, diameter, min_bend_radius_d).

    The last rule of a kind wins, as a later YAML entry overrides an earlier one.
    """
    declared = {spec.kind: spec for spec in rules if not spec.is_field}
    diameter = float(task.diameter)

    def resolve(kind: str) -> tuple[float, str]:
        spec = declared.get(kind)
        return (DEFAULT_DIAMETERS[kind] if spec is None else spec.diameters) * diameter, \
            kind if spec is None else spec.name

    bend, bend_name = resolve("bend-radius")
    override = getattr(task, "min_bend_radius_d", None)
    if override is not None:
        bend = float(override) * diameter
    straight, straight_name = resolve("port-straight")
    spacing, spacing_name = resolve("bend-spacing")
    return ManufacturingRules(bend, straight, spacing, bend_name, straight_name, spacing_name)
