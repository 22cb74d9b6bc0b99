"""Model zoo: trained detectors shipped as safetensors + a JSON card, checked by sha256 at load.

``load(name)`` returns a ready :class:`~hydra_env.perception.detector.Detector` in eval mode;
``available()`` lists what ships; ``ZOO_SPECS`` says how each is trained (``hydra-env train-zoo``
reproduces all). A card records architecture, domain, seed, grid, the training command, the
validation AP per class and the weights' sha256; a missing, corrupt or mismatching file raises
:class:`ZooError` naming it. Never pickle: weights are plain tensors.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from safetensors.torch import load_file, save_file

from hydra_env.perception.detector import Detector
from hydra_env.perception.types import ModelInfo

__all__ = ["ZOO_DIR", "ZOO_ENV_VAR", "ZOO_SPECS", "zoo_root", "ModelCard", "ZooError", "ZooSpec", "available", "card", "load",
           "load_collaborative", "save"]

ZOO_DIR = Path(__file__).resolve().parent / "weights"
"""Where the shipped weights and cards live (package data)."""
ZOO_ENV_VAR = "HYDRA_ENV_ZOO"
"""Environment variable naming another default zoo folder (e.g. your own retrained models)."""


def zoo_root(root: str | os.PathLike[str] | None = None) -> Path:
    """``root`` if given, else ``$HYDRA_ENV_ZOO`` if set, else the shipped zoo."""
    if root is not None:
        return Path(root)
    env = os.environ.get(ZOO_ENV_VAR)
    return Path(env) if env else ZOO_DIR


@dataclass(frozen=True)
class ZooSpec:
    """How a zoo model is trained: its architecture, sensor domain and seed."""

    arch: str
    domain: str
    seed: int
    role: str  # the agent kind it plays in the paper's settings
    collaborative: bool = False  # also jointly trained with the ego's fusion net (hydra-env train --collaborative)
    steps: int | None = None  # optimizer steps, if not TrainConfig's default (2000)


ZOO_SPECS: dict[str, ZooSpec] = {
    "pp-d0-s0": ZooSpec("pointpillars", "d0", 0, "E_P / H_P: the ego and its homogeneous collaborators",
                        collaborative=True),
    "pp-d1-s1": ZooSpec("pointpillars", "d1", 1, "X_P: PointPillars trained independently on domain d1"),
    "pp-d2-s2": ZooSpec("pointpillars", "d2", 2, "X_P: PointPillars trained independently on domain d2 (16 beams)",
                        steps=3000),
    "pp-d0-s7": ZooSpec("pointpillars", "d0", 7, "X_P: the ego's domain, another seed only (hardest latent case)"),
    "second-d0-s3": ZooSpec("second", "d0", 3, "X_S: architecture-heterogeneous (SECOND)", steps=3000),
    "voxelnet-d0-s4": ZooSpec("voxelnet", "d0", 4, "X_V: architecture-heterogeneous (VoxelNet)", steps=3000),
}


class ZooError(RuntimeError):
    """A zoo model is unknown, missing, corrupt or inconsistent with its card; the message names it."""


@dataclass(frozen=True)
class ModelCard:
    """The JSON card shipped beside a model's weights."""

    info: ModelInfo
    training_command: str
    validation_ap: dict[str, Any]  # APTable.as_dict() on the held-out split
    num_parameters: int
    sha256: str
    collaborative: dict[str, Any] | None = None
    """For the ego model: the fusion net's training command and validation figures (its weights,
    ``fusion.*`` and ``fused_head.*``, are in the same file)."""

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        out["info"] = self.info.to_json()
        return out

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ModelCard:
        d = dict(data)
        d["info"] = ModelInfo.from_json(d["info"])
        return cls(**d)


def _paths(name: str, root: Path) -> tuple[Path, Path]:
    return root / f"{name}.safetensors", root / f"{name}.json"


def available(root: str | os.PathLike[str] | None = None) -> list[str]:
    """Names of the models whose weights and card are present."""
    base = zoo_root(root)
    return sorted(p.stem for p in base.glob("*.json") if (base / f"{p.stem}.safetensors").exists())


def card(name: str, root: str | os.PathLike[str] | None = None) -> ModelCard:
    """The card of zoo model ``name``."""
    base = zoo_root(root)
    _, card_path = _paths(name, base)
    if not card_path.exists():
        known = available(base)
        raise ZooError(f"no model {name!r} in the zoo at {base} (card {card_path.name} missing); available: {known}")
    try:
        return ModelCard.from_json(json.loads(card_path.read_text()))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise ZooError(f"model card is malformed ({exc!r}): {card_path}") from exc


def _verified_state(name: str, base: Path) -> tuple[ModelCard, dict[str, Any], Path]:
    """Card, tensors and path of ``name`` after checking the weights' sha256 against the card."""
    meta = card(name, base)
    weights_path, _ = _paths(name, base)
    try:
        data = weights_path.read_bytes()
    except FileNotFoundError:
        raise ZooError(f"weights of {name!r} are missing: {weights_path}") from None
    digest = hashlib.sha256(data).hexdigest()
    if digest != meta.sha256:
        raise ZooError(f"weights of {name!r} are corrupt or replaced (sha256 {digest[:12]}..., card says "
                       f"{meta.sha256[:12]}...): {weights_path}")
    try:
        return meta, load_file(str(weights_path)), weights_path
    except Exception as exc:  # safetensors header errors
        raise ZooError(f"weights of {name!r} cannot be read ({exc}): {weights_path}") from exc


def _load_into(module: Any, state: dict[str, Any], name: str, path: Path) -> None:
    try:
        module.load_state_dict(state, strict=True)
    except Exception as exc:  # missing / unexpected keys, shape mismatches
        raise ZooError(f"weights of {name!r} do not fit the model ({exc}): {path}") from exc


def load(name: str, root: str | os.PathLike[str] | None = None) -> Detector:
    """The trained detector ``name`` in eval mode; its weights' sha256 must match the card."""
    meta, state, path = _verified_state(name, zoo_root(root))
    model = Detector(meta.info)
    _load_into(model, {k: v for k, v in state.items() if not k.startswith(_COLLAB_PREFIXES)}, name, path)
    return model.eval()


def load_collaborative(name: str = "pp-d0-s0", root: str | os.PathLike[str] | None = None) -> Any:
    """The ego's :class:`~hydra_env.perception.collaborative.CollaborativeModel` (detector + fusion)."""
    from hydra_env.perception.collaborative import CollaborativeModel

    meta, state, path = _verified_state(name, zoo_root(root))
    if meta.collaborative is None or not any(k.startswith(_COLLAB_PREFIXES) for k in state):
        raise ZooError(f"zoo model {name!r} ships no fusion net (train it with `hydra-env train-collab`): {path}")
    model = CollaborativeModel(Detector(meta.info), dict(meta.collaborative.get("fusion_options", {})))
    _load_into(model, {(k if k.startswith(_COLLAB_PREFIXES) else f"detector.{k}"): v for k, v in state.items()},
               name, path)
    return model.eval()


_COLLAB_PREFIXES = ("fusion.", "fused_head.")


def save(model: Any, validation_ap: dict[str, Any], training_command: str,
         root: str | os.PathLike[str] | None = None, collaborative: dict[str, Any] | None = None) -> ModelCard:
    """Write a Detector (or a CollaborativeModel, with ``collaborative`` metadata) as
    ``<name>.safetensors`` + ``<name>.json`` into the zoo folder."""
    base = zoo_root(root)
    base.mkdir(parents=True, exist_ok=True)
    weights_path, card_path = _paths(model.info.name, base)
    state = {k.removeprefix("detector."): v.detach().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(weights_path), metadata={"name": model.info.name, "arch": model.info.arch})
    meta = ModelCard(
        info=model.info,
        training_command=training_command,
        validation_ap=validation_ap,
        num_parameters=sum(p.numel() for p in model.parameters()),
        sha256=hashlib.sha256(weights_path.read_bytes()).hexdigest(),
        collaborative=collaborative,
    )
    card_path.write_text(json.dumps(meta.to_json(), indent=1))
    return meta
