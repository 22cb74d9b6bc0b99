"""Trained feature aligners in the zoo: ``<zoo>/aligners/<name>.safetensors`` + a signed JSON card.

An aligner (:class:`~hydra_env.perception.aligner.FeatureAligner`) belongs to one sender model and
one receiver (the ego's collaborative model): its card records both names *and the sha256 of both
models' weights*, so an aligner is refused once either model is retrained (it would align to maps
that no longer exist). The card is signed as the zoo's model cards are
(:data:`hydra_env.perception.zoo.CARD_SCHEME`), names obey the same pattern, weights must fit the
card's model exactly and be finite; cards and weights are read as the zoo's are (regular files
only, capped at :data:`~hydra_env.perception.zoo.CARD_MAX_BYTES` and
:data:`~hydra_env.perception.zoo.WEIGHTS_MAX_BYTES`: a FIFO or a link to ``/dev/zero`` is refused
unread); every fault is a :class:`~hydra_env.perception.zoo.ZooError` naming the file.
``method`` says how it was trained: ``heal`` (backward alignment to a frozen receiver,
:mod:`hydra_env.training.train_aligner`) or ``e2e`` (jointly with the receiver's fusion net,
:mod:`hydra_env.training.train_e2e`).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from safetensors.torch import load as load_safetensors
from safetensors.torch import save as save_safetensors

from hydra_env.core.checks import INT64_MAX, show
from hydra_env.perception import zoo
from hydra_env.perception.aligner import FeatureAligner

__all__ = ["ALIGNER_METHODS", "ALIGNER_SUBDIR", "AlignerCard", "aligner_card", "aligner_root", "available_aligners",
           "chained_training", "load_aligner", "save_aligner"]

ALIGNER_SUBDIR = "aligners"
"""Aligners live in this folder of the zoo (apart from the models, which ``zoo.available`` lists)."""
ALIGNER_METHODS: tuple[str, ...] = ("heal", "e2e")


@dataclass(frozen=True)
class AlignerCard:
    """The JSON card of one aligner (``sha256`` over the card, which holds ``weights_sha256``)."""

    name: str
    method: str
    sender: str
    sender_weights_sha256: str
    receiver: str
    receiver_weights_sha256: str
    options: dict[str, Any]
    training_command: str
    training: dict[str, Any]  # steps, minutes, ...
    validation: dict[str, Any]  # local-decoding AP and the like, on the validation split
    num_parameters: int
    weights_sha256: str
    sha256: str

    @property
    def total_steps(self) -> int:
        """Optimizer steps of every stage behind this aligner (its own, plus its ``--init-from`` chain)."""
        return _chain_totals(self.training)[0]

    @property
    def total_minutes(self) -> float:
        """Training minutes of every stage behind this aligner."""
        return _chain_totals(self.training)[1]


def _chain_totals(training: dict[str, Any]) -> tuple[int, float]:
    """Steps and minutes of a card's whole training chain (its own figures where it has no chain)."""
    return (int(training.get("total_steps", training.get("steps", 0))),
            float(training.get("total_minutes", training.get("train_minutes", 0.0))))


def chained_training(start: dict[str, Any], own: dict[str, Any], start_name: str) -> dict[str, Any]:
    """Card fields of an aligner trained from aligner ``start_name`` (whose card's ``training`` is
    ``start``): the start's name and the steps and minutes of the whole chain, so that a cost read
    from the card counts every stage even where the start's own card was overwritten."""
    steps, minutes = _chain_totals(start)
    return {"init_from": start_name, "total_steps": steps + int(own["steps"]),
            "total_minutes": round(minutes + float(own["train_minutes"]), 1)}


_TYPES: dict[str, type] = {"name": str, "method": str, "sender": str, "sender_weights_sha256": str, "receiver": str,
                           "receiver_weights_sha256": str, "options": dict, "training_command": str,
                           "training": dict, "validation": dict, "num_parameters": int, "weights_sha256": str,
                           "sha256": str}


def aligner_root(root: str | os.PathLike[str] | None = None) -> Path:
    """The aligner folder of the zoo ``root`` (default as :func:`hydra_env.perception.zoo.zoo_root`)."""
    return zoo.zoo_root(root) / ALIGNER_SUBDIR


def available_aligners(root: str | os.PathLike[str] | None = None) -> list[str]:
    """Names of the aligners whose card and weights are present."""
    base = aligner_root(root)
    return sorted(p.stem for p in base.glob("*.json") if (base / f"{p.stem}.safetensors").is_file())


def _paths(name: str, root: str | os.PathLike[str] | None) -> tuple[Path, Path]:
    zoo.check_model_name(name)
    base = aligner_root(root)
    return base / f"{name}.safetensors", base / f"{name}.json"


def _parse(raw: dict[str, Any], name: str, path: Path) -> AlignerCard:
    known = [f.name for f in fields(AlignerCard)]
    missing = [k for k in known if k not in raw]
    unknown = [k for k in raw if k not in known]
    if missing or unknown:
        raise zoo.ZooError(f"aligner card fields missing {missing} / unknown {unknown}: {path}")
    for k, t in _TYPES.items():
        if not isinstance(raw[k], t) or (t is int and isinstance(raw[k], bool)):
            raise zoo.ZooError(f"aligner card field {k!r} must be {t.__name__}; got {show(raw[k], 80)}: {path}")
    try:  # the costs read from a card (total_steps, total_minutes) neither coerce a string nor overflow
        zoo.check_training_figures(raw["training"], "training.")
        if not 0 <= raw["num_parameters"] <= INT64_MAX:
            raise ValueError(f"card field 'num_parameters' must be an int in [0, {INT64_MAX}]; got "
                             f"{show(raw['num_parameters'], 80)}")
    except ValueError as exc:
        raise zoo.ZooError(f"aligner card is malformed ({exc}): {path}") from None
    card = AlignerCard(**raw)
    if card.name != name:
        raise zoo.ZooError(f"aligner card names {card.name!r}, not {name!r} as its file does: {path}")
    if card.method not in ALIGNER_METHODS:
        raise zoo.ZooError(f"aligner card method must be one of {ALIGNER_METHODS}; got {card.method!r}: {path}")
    digest = zoo.card_sha256(raw)
    if digest != card.sha256:
        raise zoo.ZooError(f"aligner card of {name!r} was edited or is corrupt (sha256 {digest[:12]}..., card says "
                           f"{card.sha256[:12]}...): {path}")
    return card


def aligner_card(name: str, root: str | os.PathLike[str] | None = None) -> AlignerCard:
    """The checked card of aligner ``name`` (its weights are not read)."""
    _, card_path = _paths(name, root)
    if not card_path.exists():
        raise zoo.ZooError(f"no aligner {name!r} in {card_path.parent}; available: {available_aligners(root)}")
    raw = zoo.read_json_object(card_path, f"aligner card of {name!r}", zoo.CARD_MAX_BYTES,
                               "a zoo card (zoo.CARD_MAX_BYTES)")
    return _parse(raw, name, card_path)


def _model_digest(name: str, root: str | os.PathLike[str] | None) -> str:
    return zoo.card(name, root).weights_sha256


def load_aligner(name: str, root: str | os.PathLike[str] | None = None) -> tuple[AlignerCard, FeatureAligner]:
    """Card and aligner (eval mode) of ``name``, after checking the card, both models' current
    weights against the card's digests, and the weights against the card's model."""
    weights_path, card_path = _paths(name, root)
    card = aligner_card(name, root)
    models = {}
    for role in ("sender", "receiver"):
        try:
            models[role] = zoo.card(getattr(card, role), root)
        except zoo.ZooError as exc:  # a name that is no zoo model's, or a model card that is not there
            raise zoo.ZooError(f"{card_path}: field {role!r} of aligner {name!r}: {exc}") from None
    for role, meta in models.items():
        model, digest = meta.info.name, meta.weights_sha256
        if digest != getattr(card, f"{role}_weights_sha256"):
            raise zoo.ZooError(f"aligner {name!r} was trained for {role} {model!r} with weights sha256 "
                               f"{getattr(card, f'{role}_weights_sha256')[:12]}..., but the zoo's {model!r} has "
                               f"{digest[:12]}...: retrain the aligner (its card's command): {card_path}")
    data = zoo.read_bytes(weights_path, f"weights of aligner {name!r}", zoo.WEIGHTS_MAX_BYTES,
                          "a zoo weights file (zoo.WEIGHTS_MAX_BYTES)")
    digest = hashlib.sha256(data).hexdigest()
    if digest != card.weights_sha256:
        raise zoo.ZooError(f"weights of aligner {name!r} are corrupt or replaced (sha256 {digest[:12]}..., card says "
                           f"{card.weights_sha256[:12]}...): {weights_path}")
    try:
        state = load_safetensors(data)
        aligner = FeatureAligner(models["sender"].info, models["receiver"].info, **card.options)
    except zoo.ZooError:
        raise
    except Exception as exc:  # safetensors header errors, bad options
        raise zoo.ZooError(f"aligner {name!r} cannot be built or read ({exc}): {weights_path}") from None
    zoo.check_state_dict(aligner.state_dict(), state, weights_path)
    aligner.load_state_dict(state, strict=True)
    return card, aligner.eval()


def save_aligner(aligner: FeatureAligner, name: str, method: str, training_command: str, training: dict[str, Any],
                 validation: dict[str, Any], root: str | os.PathLike[str] | None = None) -> AlignerCard:
    """Write ``aligner`` as ``<zoo>/aligners/<name>`` with a signed card naming its sender and receiver."""
    if method not in ALIGNER_METHODS:
        raise ValueError(f"save_aligner: method must be one of {ALIGNER_METHODS}; got {method!r}")
    weights_path, card_path = _paths(name, root)
    state = {k: v.detach().cpu().contiguous() for k, v in aligner.state_dict().items()}
    blob = save_safetensors(state, metadata={"name": name, "sender": aligner.source.name,
                                             "receiver": aligner.target.name})
    body = json.loads(json.dumps({
        "name": name, "method": method, "sender": aligner.source.name,
        "sender_weights_sha256": _model_digest(aligner.source.name, root), "receiver": aligner.target.name,
        "receiver_weights_sha256": _model_digest(aligner.target.name, root), "options": aligner.options(),
        "training_command": training_command, "training": training, "validation": validation,
        "num_parameters": sum(p.numel() for p in aligner.parameters()),
        "weights_sha256": hashlib.sha256(blob).hexdigest(),
    }))
    raw = {**body, "sha256": zoo.card_sha256(body)}
    card_path.parent.mkdir(parents=True, exist_ok=True)
    zoo.write_atomic(weights_path, blob)
    zoo.write_atomic(card_path, json.dumps(raw, indent=1).encode("utf-8"))
    return _parse(raw, name, card_path)
