"""A dataset wrapper that reports, with each item, which LeRobot functions the process that made it uses.

Imported by name in spawned DataLoader workers (the test puts this folder on ``sys.path``); it imports
nothing of lerobot_curveflow, so it cannot install anything itself.
"""

import os

import torch


class ReportingDataset(torch.utils.data.Dataset):
    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, idx):
        from lerobot.datasets import dataset_reader

        item = dict(self.dataset[idx])
        item["probe.pid"] = os.getpid()
        item["probe.get_item"] = dataset_reader.DatasetReader.get_item.__module__
        item["probe.decode_video_frames"] = dataset_reader.decode_video_frames.__module__
        return item
