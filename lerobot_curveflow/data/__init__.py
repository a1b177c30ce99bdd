"""Demonstration datasets (LeRobotDataset v3): collector, tiny test datasets, viewer."""
