"""Fetch point-cloud envs (Push, PickAndPlace, Reach), variants, scripted experts and the EnvConfig.

Importing this package is cheap: MuJoCo and gymnasium-robotics load when an env is created.
"""
