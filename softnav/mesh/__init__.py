"""The hexahedral mesh of the robot with tagged regions (base, tip, chamber walls, the wrap)."""
