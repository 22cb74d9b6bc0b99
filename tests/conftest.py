"""Shared test helpers."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_in_fresh_process(code: str, hash_seed: str) -> str:
    """stdout of ``code`` run by a new interpreter (other hash salt) with the repo on ``sys.path``."""
    prelude = f"import sys; sys.path[:0] = [{str(ROOT)!r}, {str(ROOT / 'tests')!r}];"
    out = subprocess.run([sys.executable, "-c", prelude + code], capture_output=True, text=True, check=True,
                         env={"PYTHONHASHSEED": hash_seed, "PATH": ""})
    return out.stdout.strip()
