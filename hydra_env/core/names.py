"""Names that configs check against, defined below both the configs and the code that implements them.

``hydra_env.config`` validates ``stage2_merge`` and model names without importing the merge
operators (``hydra_env.collab.merge``) or the zoo (``hydra_env.perception.zoo``, which imports
torch); those modules take the same names from here, so the two can never drift apart.
"""

from __future__ import annotations

import re

__all__ = ["DEVICE_PATTERN", "MERGE_OPERATORS", "MODEL_NAME_PATTERN", "is_device_name", "is_model_name"]

MERGE_OPERATORS: tuple[str, ...] = ("nms", "anchor", "calibrated", "wbf")
"""Stage-2 merge operators (:func:`hydra_env.collab.merge.merge_detections`, ``EnvConfig.stage2_merge``
and ``stage1_box_merge``): greedy NMS, anchor preference, per-source calibration, weighted box fusion."""

MODEL_NAME_PATTERN = r"(?!.*\.\.)[A-Za-z0-9][A-Za-z0-9._-]{0,127}"
"""A zoo model or aligner name: letters, digits, ``.``, ``_``, ``-``; no path separator, no ``..``,
at most 128 characters (a name becomes a file name inside the zoo folder)."""

_MODEL_NAME = re.compile(MODEL_NAME_PATTERN)


def is_model_name(value: object) -> bool:
    """Whether ``value`` is a str matching :data:`MODEL_NAME_PATTERN` in full."""
    return isinstance(value, str) and _MODEL_NAME.fullmatch(value) is not None


DEVICE_PATTERN = r"cpu|cuda(:[0-9]{1,3})?"
"""A torch device the env accepts (``EnvConfig.device``): the CPU or a CUDA device, by index or not."""


def is_device_name(value: object) -> bool:
    """Whether ``value`` is a str matching :data:`DEVICE_PATTERN` in full (availability is checked when
    the env is built: :func:`hydra_env.perception.device.resolve_device`)."""
    return isinstance(value, str) and re.fullmatch(DEVICE_PATTERN, value) is not None
