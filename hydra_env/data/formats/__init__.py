"""Recorded datasets as frame sources, and writers of their layouts.

* :class:`OPV2VDataset` - OPV2V / V2XSet / OPV2V-H (``{train,validate,test}/<scenario>/<agent>/<frame>.yaml|.pcd``);
* :class:`V2XRealDataset` - V2X-Real (OPV2V's layout, ``.bin`` clouds, its ``dataset_mode``);
* :class:`DAIRV2XDataset` - DAIR-V2X-C (``cooperative/``, ``vehicle-side/``, ``infrastructure-side/``);
* :func:`export_opv2v`, :func:`export_dair` - a frame source (the synthetic world) written in those
  layouts, all or nothing;
* :func:`open_dataset` - one entry point by format name (what ``hydra-env bench --data`` uses).

By job: ``pcd`` (point clouds), ``yaml_io`` (safe yaml / JSON), ``fields`` (typed fields with
errors naming file, field, value), ``geometry`` (poses and boxes), ``classes`` (the class map),
``recorded`` (the shared frame-source side), ``opv2v``, ``v2xreal``, ``dair`` (readers), ``export`` (writers),
``views`` (agent subsets), ``errors``. Reading and writing need the ``[datasets]`` extra
(``pypcd4``, ``PyYAML``); importing this package does not. Conventions: ``docs/datasets.md``.
"""

from __future__ import annotations

import os
from typing import Any

from hydra_env.data.formats.classes import CLASS_MAP, IGNORED_TYPES, label_of
from hydra_env.data.formats.dair import DAIRV2XDataset
from hydra_env.data.formats.errors import DatasetFormatError
from hydra_env.data.formats.export import export_dair, export_opv2v
from hydra_env.data.formats.opv2v import OPV2VDataset
from hydra_env.data.formats.recorded import ALL_DOMAINS, BoxMargins, RecordedDataset
from hydra_env.data.formats.v2xreal import V2XRealDataset
from hydra_env.data.formats.views import AgentSelection, SequenceSelection, dair_pairs
from hydra_env.data.frame import FrameSource

__all__ = ["ALL_DOMAINS", "CLASS_MAP", "EXPORT_FORMATS", "FORMATS", "IGNORED_TYPES", "AgentSelection", "BoxMargins",
           "DAIRV2XDataset", "DatasetFormatError", "OPV2VDataset", "RecordedDataset", "SequenceSelection", "V2XRealDataset", "dair_pairs",
           "export_dair", "export_dataset", "export_opv2v", "label_of", "open_dataset"]

FORMATS: tuple[str, ...] = ("opv2v", "v2xset", "opv2v-h", "v2xreal", "dair", "hydra")
"""Names :func:`open_dataset` takes: the OPV2V layout under its three names, DAIR-V2X-C, and
hydra-env's own on-disk format (``DiskDataset``, written by ``write_dataset``)."""


def open_dataset(root: str | os.PathLike[str], format: str, split: str | None = "test", **options: Any) -> FrameSource:
    """The frame source of the dataset at ``root`` in ``format`` (one of :data:`FORMATS`).

    ``split``: OPV2V's split folder (``train``, ``validate``, ``test``; None: ``root`` is the split);
    for DAIR-V2X-C None or the default ``"test"`` reads every pair, a path reads that JSON list of
    vehicle frame ids; ignored for ``hydra``. ``options`` go to the reader (``domains``,
    ``cache_frames``, ``margins``)."""
    fmt = format.lower() if isinstance(format, str) else format
    if fmt in ("opv2v", "v2xset", "opv2v-h"):
        return OPV2VDataset(root, split, **options)
    if fmt == "v2xreal":
        return V2XRealDataset(root, split, **options)
    if fmt == "dair":
        dair_split = None if split in (None, "test") else split
        return DAIRV2XDataset(root, dair_split, **options)
    if fmt == "hydra":
        from hydra_env.data.storage import DiskDataset

        return DiskDataset(root, **options)
    raise ValueError(f"unknown dataset format {format!r}; valid: {list(FORMATS)}")


EXPORT_FORMATS: tuple[str, ...] = ("opv2v", "dair")
"""Layouts :func:`export_dataset` writes."""


def export_dataset(source: FrameSource, out_dir: str | os.PathLike[str], format: str, **options: Any) -> os.PathLike[str]:
    """Write ``source`` in ``format`` (one of :data:`EXPORT_FORMATS`) to ``out_dir``, all or nothing;
    ``options`` go to :func:`export_opv2v` (``split``, ``domain``, ``sequences``, ``overwrite``,
    ``progress``, ``hit_ids``, ``encoding``, ``max_cav``) or :func:`export_dair` (the same but
    ``split`` and ``max_cav``). A DAIR export needs a roadside unit in every sequence: generate junctions, e.g.
    ``DatasetConfig(scenario=ScenarioConfig(layout_kind="intersection", num_rsus=(1, 2)))``."""
    fmt = format.lower() if isinstance(format, str) else format
    if fmt == "opv2v":
        return export_opv2v(source, out_dir, **options)
    if fmt == "dair":
        return export_dair(source, out_dir, **options)
    raise ValueError(f"unknown export format {format!r}; valid: {list(EXPORT_FORMATS)}")
