"""`LearnedRouter`: a PPO-trained central router (Stable-Baselines3) run as a `FusionPolicy`.

It acts on the plain env exactly as it was trained on ``hydra_env/CentralRouter-v0``: the same
slot assignment (:class:`hydra_env.env.slots.SlotAssigner`) and the same observation
(:class:`hydra_env.env.router_features.RouterObservation`), then the policy network's most likely
action (``deterministic=True``) gives a route per slot and the ego's alignment; collaborators
beyond the slots are dropped. Checkpoints are safetensors (the SB3 policy's state dict) plus a
JSON card (slots, network, feature names, training arguments and results); nothing is pickled.
``LearnedRouter.load()`` loads the shipped ``policies/weights/router-churn``; train a new one with
``python -m policies.train_router``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hydra_env.env.router_features import EGO_FEATURES, SLOT_FEATURES, RouterObservation
from hydra_env.env.slots import SlotAssigner
from hydra_env.env.types import Alignment, Route
from policies.base import EGO

__all__ = ["DEFAULT_CHECKPOINT", "LearnedRouter", "RouterCard", "build_policy", "load_checkpoint", "save_checkpoint"]

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "router-churn"
"""The shipped router: ``router-churn.safetensors`` + ``router-churn.json``."""


@dataclass(frozen=True)
class RouterCard:
    """What a router checkpoint was trained with (the JSON beside its weights)."""

    slots: int
    net_arch: tuple[int, ...]
    smoothing: bool
    slot_features: tuple[str, ...]
    ego_features: tuple[str, ...]
    training: dict[str, Any]
    results: dict[str, Any]

    @classmethod
    def new(cls, slots: int, net_arch: tuple[int, ...], smoothing: bool, training: dict[str, Any],
            results: dict[str, Any]) -> RouterCard:
        """The card of a router trained now, on this hydra_env's feature set."""
        return cls(slots, tuple(net_arch), smoothing, SLOT_FEATURES, EGO_FEATURES, training, results)

    def to_json(self) -> dict[str, Any]:
        return {"slots": self.slots, "net_arch": list(self.net_arch), "smoothing": self.smoothing,
                "slot_features": list(self.slot_features), "ego_features": list(self.ego_features),
                "training": self.training, "results": self.results}


def build_policy(slots: int, net_arch: tuple[int, ...]) -> Any:
    """A fresh SB3 ``MultiInputActorCriticPolicy`` for the router's spaces (weights to be loaded)."""
    import torch
    from gymnasium import spaces
    from stable_baselines3.common.policies import MultiInputActorCriticPolicy

    view = RouterObservation(slots, 1, 1.0)
    return MultiInputActorCriticPolicy(view.space(), spaces.MultiDiscrete(np.full(slots + 1, 3)),
                                       lambda _: 0.0, net_arch=list(net_arch), activation_fn=torch.nn.Tanh)


def _paths(path: str | Path) -> tuple[Path, Path]:
    p = Path(path)
    stem = p.with_suffix("") if p.suffix in (".safetensors", ".json") else p
    return stem.with_name(stem.name + ".safetensors"), stem.with_name(stem.name + ".json")


def save_checkpoint(policy: Any, card: RouterCard, path: str | Path) -> tuple[Path, Path]:
    """Write ``<path>.safetensors`` (the policy's state dict) and ``<path>.json`` (the card)."""
    from safetensors.torch import save_file

    weights, meta = _paths(path)
    weights.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}, str(weights))
    meta.write_text(json.dumps(card.to_json(), indent=2) + "\n")
    return weights, meta


def load_checkpoint(path: str | Path = DEFAULT_CHECKPOINT) -> tuple[Any, RouterCard]:
    """The SB3 policy (eval mode) and card of a checkpoint; clear errors for missing/stale files."""
    from safetensors.torch import load_file

    weights, meta = _paths(path)
    for f in (weights, meta):
        if not f.is_file():
            raise FileNotFoundError(f"router checkpoint file {f} not found "
                                    "(train one: python -m policies.train_router)")
    raw = json.loads(meta.read_text())
    card = RouterCard(int(raw["slots"]), tuple(int(n) for n in raw["net_arch"]), bool(raw["smoothing"]),
                      tuple(raw["slot_features"]), tuple(raw["ego_features"]), raw.get("training", {}),
                      raw.get("results", {}))
    if card.slot_features != SLOT_FEATURES or card.ego_features != EGO_FEATURES:
        raise ValueError(f"router checkpoint {meta} was trained on features {list(card.slot_features)} + "
                         f"{list(card.ego_features)}; this hydra_env computes {list(SLOT_FEATURES)} + "
                         f"{list(EGO_FEATURES)}: retrain it (python -m policies.train_router)")
    policy = build_policy(card.slots, card.net_arch)
    try:
        policy.load_state_dict(load_file(str(weights)))
    except (RuntimeError, OSError, ValueError) as exc:
        raise ValueError(f"router checkpoint {weights} does not fit a {card.slots}-slot router with "
                         f"net_arch {list(card.net_arch)}: {exc}") from exc
    policy.set_training_mode(False)
    return policy, card


class LearnedRouter:
    """A trained router as a benchmark policy (see the module docstring)."""

    name = "learned"

    def __init__(self, path: str | Path | None = None, deterministic: bool = True) -> None:
        self.policy, self.card = load_checkpoint(path if path is not None else DEFAULT_CHECKPOINT)
        self.slots = self.card.slots
        self.deterministic = bool(deterministic)
        self.assigner = SlotAssigner(self.slots)
        self.view: RouterObservation | None = None
        self._last: dict[str, Any] = {}

    @classmethod
    def load(cls, path: str | Path | None = None, deterministic: bool = True) -> LearnedRouter:
        """The router of checkpoint ``path`` (default: the shipped ``router-churn``)."""
        return cls(path, deterministic)

    def reset(self, env: Any) -> None:
        self.assigner.reset()
        self.view = RouterObservation.for_env(env, self.slots)
        self._last = {}

    def observe(self, observations: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """Update the slots with this frame's live collaborators and build the router observation."""
        if self.view is None:
            raise RuntimeError("LearnedRouter.reset(env) must be called before act()")
        collaborators = {a: o for a, o in observations.items() if a != EGO}
        state = self.assigner.update(list(collaborators))
        return self.view.build(observations[EGO], collaborators, state)

    def act(self, observations: Mapping[str, Any], infos: Mapping[str, Any]) -> dict[str, Any]:  # noqa: ARG002
        obs = self.observe(observations)
        action, _ = self.policy.predict(obs, deterministic=self.deterministic)
        action = np.asarray(action).reshape(-1)
        state = self.assigner.state
        actions: dict[str, Any] = {EGO: np.array([int(action[-1]), int(self.card.smoothing)], dtype=np.int64)}
        for i, agent in enumerate(state.occupants):
            if agent is not None:
                actions[agent] = int(action[i])
        for agent in state.overflow:
            actions[agent] = int(Route.DROP)
        self._last = {"routes": {a: Route(v).name for a, v in actions.items() if a != EGO},
                      "alignment": Alignment(int(action[-1])).name}
        return actions

    def explain(self) -> dict[str, Any]:
        """Routes and alignment of the last step."""
        return dict(self._last)
