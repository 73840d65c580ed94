"""Solids: DEM for rigid cylinders and gate kinematics."""
