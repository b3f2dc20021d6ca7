"""Demonstration datasets in the LeRobot v3.0 layout: a writer and a torch-free reader.

    write_dataset(root, episodes, fps=25)      # episodes: dicts of state, action, images, task
    dataset = LeRobotV3Dataset(root)           # numpy episodes and frames, plus stats.json
"""

from ravel_jax.datasets.reader import LeRobotV3Dataset
from ravel_jax.datasets.writer import write_dataset

__all__ = ["LeRobotV3Dataset", "write_dataset"]
