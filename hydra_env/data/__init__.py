"""Datasets: the embedded synthetic dataset (generated on demand or served from disk) and `Frame`."""

from hydra_env.data.frame import Frame, FrameSource
from hydra_env.data.storage import DatasetBusyError, DatasetFileError, DiskDataset, write_dataset
from hydra_env.data.synthetic import DatasetConfig, SyntheticDataset

__all__ = [
    "DatasetBusyError",
    "DatasetConfig",
    "DatasetFileError",
    "DiskDataset",
    "Frame",
    "FrameSource",
    "SyntheticDataset",
    "write_dataset",
]
