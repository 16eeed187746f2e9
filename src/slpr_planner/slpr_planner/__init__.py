"""SLPR planner library: NURBS pipe geometry, evaluation, routing methods and the slpr CLI."""
