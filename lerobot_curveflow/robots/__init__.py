"""Robots that run CurveFlow policies through LeRobot's ``Robot`` interface."""
