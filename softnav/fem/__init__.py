"""Finite elements of the robot: materials, model assembly, Newton solve, tip pose and sensitivities."""
