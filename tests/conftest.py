"""Shared test helpers."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session", autouse=True)
def _one_torch_thread() -> Any:
    """The whole run in one torch thread (as test_fusion.py's module and everything after
    test_sb3_vector.py already ran): the test worlds' maps are small, so a second intra-op thread
    gains little, while on a shared 2-core machine with a busy neighbour it makes every conv spin
    and wait (the 120-step churn stress: 23 s with one thread, 221 s with two, one core busy
    elsewhere). The count is restored after the run."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def run_in_fresh_process(code: str, hash_seed: str) -> str:
    """stdout of ``code`` run by a new interpreter (other hash salt) with the repo on ``sys.path``."""
    return run_in_fresh_processes([(code, hash_seed)])[0]


def run_in_fresh_processes(runs: list[tuple[str, str]]) -> list[str]:
    """:func:`run_in_fresh_process` of each ``(code, hash_seed)``, the interpreters started together (a
    test that compares fresh processes waits for the slowest, not for their sum); stdouts in order."""
    prelude = f"import sys; sys.path[:0] = [{str(ROOT)!r}, {str(ROOT / 'tests')!r}];"
    procs = [subprocess.Popen([sys.executable, "-c", prelude + code], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env={"PYTHONHASHSEED": hash_seed, "PATH": ""}) for code, hash_seed in runs]
    outs = [p.communicate() for p in procs]
    for p, (stdout, stderr) in zip(procs, outs):
        if p.returncode:
            raise subprocess.CalledProcessError(p.returncode, p.args, stdout, stderr)
    return [stdout.strip() for stdout, _ in outs]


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


def tree_paths(obj: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path to a value in a parsed JSON / YAML tree (mappings and lists, their items too): what
    the fuzz suites pick a field to corrupt from."""
    out = [prefix] if prefix else []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += tree_paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += tree_paths(v, (*prefix, i))
    return out


def set_path(obj: Any, path: tuple, value: Any) -> None:
    """Set the value at ``path`` (of :func:`tree_paths`) in ``obj``."""
    for key in path[:-1]:
        obj = obj[key]
    obj[path[-1]] = value


def copy_zoo(out: Path, models: tuple[str, ...], aligners: tuple[str, ...] = ()) -> Path:
    """A private zoo at ``out`` holding copies of the shipped ``models`` and ``aligners`` (card and weights)."""
    import shutil

    from hydra_env.perception import zoo

    (out / "aligners").mkdir(parents=True, exist_ok=True)
    for name in models:
        for ext in ("json", "safetensors"):
            shutil.copy(zoo.ZOO_DIR / f"{name}.{ext}", out / f"{name}.{ext}")
    for name in aligners:
        for ext in ("json", "safetensors"):
            shutil.copy(zoo.ZOO_DIR / "aligners" / f"{name}.{ext}", out / "aligners" / f"{name}.{ext}")
    return out
