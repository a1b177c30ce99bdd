"""Demonstration datasets (LeRobotDataset v3): collector, layouts from the dataset, viewer, opt-in readers."""
