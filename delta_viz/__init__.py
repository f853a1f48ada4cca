"""Seeing the robot: 3D markers of the Delta, the visualiser node, animations of bags."""
