"""The shipped weights of the example plug-ins: a safetensors file and a JSON card beside it.

Each model ``<name>`` ships as ``weights/<name>.safetensors`` (plain tensors, never a pickle) and
``weights/<name>.json``, its card: what it is (``kind``, ``info``: its :class:`ModelInfo`, the
module options it was built with), how it was trained (``training_command`` and the figures that
run measured) and ``weights_sha256``, the sha256 of the weights file's bytes.

:func:`load_weights` checks, before a tensor is handed to a model, each fault a
:class:`WeightsError` naming the file:

* both files are regular files under a size cap (no FIFO, device or directory, nothing huge:
  :func:`hydra_env.core.files.read_regular_file`);
* the card is a JSON object with the fields :data:`CARD_FIELDS`, its ``name`` the file's stem;
* the weights file's sha256 is the card's ``weights_sha256`` (a flipped byte, a truncated
  download, weights swapped between models);
* the weights parse as safetensors and every floating tensor is finite.

:func:`load_into` then loads the tensors into a model strictly (same names and shapes, none
missing, none extra). :func:`save_weights` writes both files atomically (what ``train.py`` does).
The digest is an integrity check, not a signature: whoever can write the folder can re-sign.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load as load_safetensors
from safetensors.torch import save as save_safetensors
from torch import nn

from hydra_env.core.files import UnsafeFileError, read_regular_file

__all__ = ["CARD_FIELDS", "CARD_MAX_BYTES", "WEIGHTS_DIR", "WEIGHTS_MAX_BYTES", "WeightsError", "card_path",
           "load_into", "load_weights", "save_weights", "sha256_hex", "weights_path"]

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
"""Where the shipped weights and cards are (package data)."""
WEIGHTS_MAX_BYTES = 16 * 2**20
"""The largest weights file read (16 MiB; the shipped ones are under 0.5 MB)."""
CARD_MAX_BYTES = 1 * 2**20
"""The largest card read (1 MiB; the shipped ones are a few KB)."""
CARD_FIELDS = ("name", "kind", "info", "options", "num_parameters", "weights_file", "weights_sha256",
               "training_command", "training")
"""The fields every card has."""


class WeightsError(RuntimeError):
    """A shipped (or retrained) weights file or card that is missing, corrupt or inconsistent; the
    message names the file."""


def weights_path(name: str, root: str | os.PathLike[str] | None = None) -> Path:
    """``<root>/<name>.safetensors`` (``root`` default: the shipped :data:`WEIGHTS_DIR`)."""
    return Path(root if root is not None else WEIGHTS_DIR) / f"{name}.safetensors"


def card_path(name: str, root: str | os.PathLike[str] | None = None) -> Path:
    """``<root>/<name>.json``, the card beside :func:`weights_path`."""
    return Path(root if root is not None else WEIGHTS_DIR) / f"{name}.json"


def sha256_hex(data: bytes) -> str:
    """The sha256 of ``data`` as 64 lowercase hex digits."""
    return hashlib.sha256(data).hexdigest()


def _read(path: Path, what: str, cap: int) -> bytes:
    try:
        return read_regular_file(path, what, cap)
    except UnsafeFileError as exc:
        raise WeightsError(str(exc)) from None
    except FileNotFoundError:
        raise WeightsError(f"{what} is missing: {path} (reinstall the package, or retrain with "
                           f"python -m hydra_plugins_example.train)") from None
    except OSError as exc:
        raise WeightsError(f"{what} cannot be read: {path} ({exc.strerror or exc})") from None


def load_weights(name: str, root: str | os.PathLike[str] | None = None) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """The card and the verified tensors of model ``name`` (module docstring); :class:`WeightsError`
    naming the file at the first fault."""
    cpath, wpath = card_path(name, root), weights_path(name, root)
    raw = _read(cpath, f"card of {name!r}", CARD_MAX_BYTES)
    try:
        card = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WeightsError(f"card of {name!r} is not valid JSON ({exc}): {cpath}") from None
    if not isinstance(card, dict):
        raise WeightsError(f"card of {name!r} is not a JSON object: {cpath}")
    missing = [k for k in CARD_FIELDS if k not in card]
    if missing:
        raise WeightsError(f"card of {name!r} lacks the fields {missing}: {cpath}")
    if card["name"] != name or card["weights_file"] != wpath.name:
        raise WeightsError(f"card of {name!r} describes {card['name']!r} / {card['weights_file']!r}, not {name!r} / "
                           f"{wpath.name!r}: {cpath}")
    data = _read(wpath, f"weights of {name!r}", WEIGHTS_MAX_BYTES)
    digest = sha256_hex(data)
    if digest != card["weights_sha256"]:
        raise WeightsError(f"weights of {name!r} are corrupt or not the card's: sha256 {digest} but the card {cpath.name} "
                           f"says {card['weights_sha256']}: {wpath}")
    try:
        tensors = load_safetensors(data)
    except Exception as exc:  # noqa: BLE001 - safetensors raises its own error types; name the file
        raise WeightsError(f"weights of {name!r} do not parse as safetensors ({type(exc).__name__}: {exc}): "
                           f"{wpath}") from None
    bad = [k for k, t in tensors.items() if t.is_floating_point() and not bool(torch.isfinite(t).all())]
    if bad:
        raise WeightsError(f"weights of {name!r} hold NaN or inf in {bad[:3]}: {wpath}")
    return card, tensors


def load_into(model: nn.Module, tensors: Mapping[str, torch.Tensor], name: str,
              root: str | os.PathLike[str] | None = None) -> None:
    """Load ``tensors`` into ``model`` strictly; a mismatch is a :class:`WeightsError` naming the file."""
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    shapes = [f"{k}: {tuple(tensors[k].shape)} vs {tuple(v.shape)}" for k, v in expected.items()
              if k in tensors and (tensors[k].shape != v.shape or tensors[k].dtype != v.dtype)]
    if missing or extra or shapes:
        raise WeightsError(f"weights of {name!r} do not fit the model (missing {missing[:3]}, unexpected {extra[:3]}, "
                           f"other shape or dtype {shapes[:3]}): {weights_path(name, root)}")
    model.load_state_dict(dict(tensors), strict=True)


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def save_weights(name: str, kind: str, model: nn.Module, info: Mapping[str, Any], options: Mapping[str, Any],
                 training_command: str, training: Mapping[str, Any],
                 root: str | os.PathLike[str] | None = None, skip_prefixes: tuple[str, ...] = ()) -> Path:
    """Write ``model``'s state (keys starting with ``skip_prefixes`` left out: frozen parts shipped
    elsewhere) and its card to ``root``; returns the card's path."""
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items() if not k.startswith(skip_prefixes)}
    data = save_safetensors(tensors)
    wpath, cpath = weights_path(name, root), card_path(name, root)
    wpath.parent.mkdir(parents=True, exist_ok=True)
    card = {"name": name, "kind": kind, "info": dict(info), "options": dict(options),
            "num_parameters": int(sum(p.numel() for k, p in model.named_parameters() if not k.startswith(skip_prefixes))),
            "weights_file": wpath.name, "weights_sha256": sha256_hex(data), "training_command": training_command,
            "training": dict(training)}
    _write_atomic(wpath, data)
    _write_atomic(cpath, (json.dumps(card, indent=1, sort_keys=False) + "\n").encode())
    return cpath
