"""Shared test helpers."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def run_in_fresh_process(code: str, hash_seed: str) -> str:
    """stdout of ``code`` run by a new interpreter (other hash salt) with the repo on ``sys.path``."""
    prelude = f"import sys; sys.path[:0] = [{str(ROOT)!r}, {str(ROOT / 'tests')!r}];"
    out = subprocess.run([sys.executable, "-c", prelude + code], capture_output=True, text=True, check=True,
                         env={"PYTHONHASHSEED": hash_seed, "PATH": ""})
    return out.stdout.strip()


def digest(*items: Any) -> str:
    """sha256 of nested mappings / lists / arrays / scalars (keys sorted): equal digests mean equal
    env outputs, byte for byte (every key counts: the env's infos hold no wall-clock timings)."""
    h = hashlib.sha256()

    def feed(x: Any) -> None:
        if isinstance(x, Mapping):
            for k in sorted(x, key=str):
                h.update(str(k).encode())
                feed(x[k])
        elif isinstance(x, (tuple, list)):
            for v in x:
                feed(v)
        elif isinstance(x, np.ndarray):
            h.update(str(x.dtype).encode() + x.tobytes())
        else:
            h.update(repr(x).encode())

    for item in items:
        feed(item)
    return h.hexdigest()
