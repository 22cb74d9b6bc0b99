"""On-disk synthetic datasets: one compressed ``.npz`` per frame plus a JSON index.

:func:`write_dataset` writes a :class:`~hydra_env.data.SyntheticDataset` as a dataset folder, all or
nothing and locked against a concurrent writer; :class:`DiskDataset` serves it back lazily with the
same interface, every file verified against the index. By job:

* :mod:`.index` - the folder's layout, the JSON index and its validation;
* :mod:`.frame_arrays` - a Frame as the named arrays of its frame file;
* :mod:`.atomic` - the write lock, temp / superseded folders and recovery after a killed writer;
* :mod:`.writer` - :func:`write_dataset`;
* :mod:`.reader` - :class:`DiskDataset`;
* :mod:`.errors` - :class:`DatasetFileError`, :class:`DatasetBusyError`.
"""

from hydra_env.data.storage.errors import DatasetBusyError, DatasetFileError
from hydra_env.data.storage.frame_arrays import frame_from_arrays, frame_to_arrays
from hydra_env.data.storage.index import FORMAT_NAME, FORMAT_VERSION
from hydra_env.data.storage.reader import DiskDataset
from hydra_env.data.storage.writer import write_dataset

__all__ = [
    "DatasetBusyError",
    "DatasetFileError",
    "DiskDataset",
    "write_dataset",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "frame_from_arrays",
    "frame_to_arrays",
]
