"""`LearnedRouter`: a PPO-trained central router (Stable-Baselines3) run as a `FusionPolicy`.

It acts on the plain env exactly as it was trained on ``hydra_env/CentralRouter-v0``: the same
slot assignment (:class:`hydra_env.env.slots.SlotAssigner`) and the same observation
(:class:`hydra_env.env.router_features.RouterObservation`), then the policy network's most likely
action (``deterministic=True``) gives a route per slot and the ego's alignment; collaborators
beyond the slots are dropped. Checkpoints are safetensors (the SB3 policy's state dict) plus a
JSON card (slots, network, feature names, training arguments and results, and the zoo's digests:
``sha256`` over card + weights); nothing is pickled, and a checkpoint that fails any check raises
:class:`RouterCheckpointError` (a ``ZooError``) naming the file.
``LearnedRouter.load()`` loads the shipped ``policies/weights/router-churn``; train a new one with
``python -m policies.train_router``.

A router trained under links that cost (issue 29) records its env on the card (``env``: route
count, ``feature_codecs``, ``observe_route_bytes``, the link and ``comm_cost``); ``reset(env)``
refuses an env whose routes or observation differ (:class:`RouterEnvMismatch`). The link's
parameters and ``comm_cost`` are recorded, not enforced: the benchmark scores one router across
links, and the reward's price does not change what the router observes. A card without ``env``
(``router-churn``) is today's 3-route router with no link. ``LearnedRouter.load(COMM_CHECKPOINT)``
loads the shipped comm router ``policies/weights/router-comm``. A card's ``slot_features`` names
its observation's columns: today's (``"basic"``) or with the ego-relative ones (``"relative"``,
``train_router --features relative``); the router builds the view its card names. A card's
``policy`` names its network: SB3's MLP over the flattened observation (a card naming none) or
``"slot_shared"``, one network every slot shares (:mod:`policies.slot_policy`,
``train_router --policy slot_shared``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hydra_env import EGO, Alignment, Route
from hydra_env.env.router_features import EGO_FEATURES, FEATURE_SETS, RouterObservation
from hydra_env.env.slots import SlotAssigner
from hydra_env.perception.zoo import ZooError, card_sha256, check_state_dict, read_bytes, write_atomic
from policies.base import check_flag, check_number, describe_value

__all__ = ["ATTACK_CHECKPOINT", "COMM_CHECKPOINT", "GuardRouter", "DEFAULT_CHECKPOINT", "MLP_POLICY", "PLAIN_ENV",
           "POLICY_KINDS", "SLOT_SHARED_POLICY", "CommRouter", "LearnedRouter", "RouterCard", "RouterCheckpointError",
           "RouterCheckpointMissing", "RouterEnvMismatch", "build_policy", "env_signature", "load_checkpoint",
           "policy_class", "save_checkpoint"]

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "router-churn"
"""The shipped router: ``router-churn.safetensors`` + ``router-churn.json``."""
COMM_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "router-comm"
"""The shipped router under links that cost (issue 29): ``router-comm.safetensors`` + ``.json``."""
ATTACK_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "router-attack"
"""The shipped router trained with liars in the arrival mix and the misjudge cost (issue 31; the
``"guard"`` view, one network every slot shares: ``"policy": "slot_shared"``)."""

MLP_POLICY = "mlp"
"""A router network kind: SB3's MLP over the flattened observation (each slot position its own weights)."""
SLOT_SHARED_POLICY = "slot_shared"
"""A router network kind: one network every slot shares (:class:`policies.slot_policy.SlotSharedPolicy`)."""
POLICY_KINDS: tuple[str, ...] = (MLP_POLICY, SLOT_SHARED_POLICY)
"""The networks a router card may name (``policy``; a card naming none is an MLP)."""

PLAIN_ENV: dict[str, Any] = {"routes": len(Route), "feature_codecs": [], "observe_route_bytes": False, "link": None,
                             "comm_cost": 0.0}
"""The env of a card without ``env``: three routes, no codecs, no link (today's env)."""

ENFORCED = ("routes", "feature_codecs", "observe_route_bytes")
"""Card ``env`` entries an env must match (what the router observes and may choose); the link's
presence is checked too, its parameters and ``comm_cost`` only recorded."""


def env_signature(config: Any) -> dict[str, Any]:
    """What a router card records of an ``EnvConfig``: routes, codecs, route sizes observed, link, price."""
    link = None if config.link is None else dataclasses.asdict(config.link)
    return {"routes": len(Route) + len(config.feature_codecs), "feature_codecs": list(config.feature_codecs),
            "observe_route_bytes": bool(config.observe_route_bytes), "link": link, "comm_cost": float(config.comm_cost)}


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
    env: dict[str, Any] = dataclasses.field(default_factory=lambda: dict(PLAIN_ENV))
    policy: str = MLP_POLICY

    @classmethod
    def new(cls, slots: int, net_arch: tuple[int, ...], smoothing: bool, training: dict[str, Any],
            results: dict[str, Any], env: dict[str, Any] | None = None, features: str = "basic",
            policy: str = MLP_POLICY) -> RouterCard:
        """The card of a router trained now, on this hydra_env's feature set ``features``
        (:data:`~hydra_env.env.router_features.FEATURE_SETS`; ``env``: :func:`env_signature` of its
        training env; None: today's plain env; ``policy``: its network, one of :data:`POLICY_KINDS`)."""
        if policy not in POLICY_KINDS:
            raise ValueError(f"RouterCard: policy must be one of {list(POLICY_KINDS)}; got {policy!r}")
        return cls(slots, tuple(net_arch), smoothing, FEATURE_SETS[features], EGO_FEATURES, training, results,
                   dict(PLAIN_ENV) if env is None else dict(env), policy)

    @property
    def features(self) -> str:
        """The name of the card's slot-feature set (``"basic"`` or ``"relative"``)."""
        return next(name for name, columns in FEATURE_SETS.items() if columns == self.slot_features)

    @property
    def routes(self) -> int:
        """Routes per slot the router chooses among."""
        return int(self.env["routes"])

    @property
    def route_bytes(self) -> bool:
        """Whether the router observes route sizes (``route_kbit``)."""
        return bool(self.env["observe_route_bytes"])

    def to_json(self) -> dict[str, Any]:
        plain = {"slots": self.slots, "net_arch": list(self.net_arch), "smoothing": self.smoothing,
                 "slot_features": list(self.slot_features), "ego_features": list(self.ego_features),
                 "training": self.training, "results": self.results}
        if self.policy != MLP_POLICY:  # a card of SB3's MLP keeps today's fields (and digest)
            plain["policy"] = self.policy
        return plain if self.env == PLAIN_ENV else {**plain, "env": self.env}


def build_policy(slots: int, net_arch: tuple[int, ...], routes: int = len(Route), route_bytes: bool = False,
                 features: str = "basic", policy: str = MLP_POLICY) -> Any:
    """A fresh SB3 policy for the router's spaces (weights to be loaded): ``MultiInputActorCriticPolicy``,
    or with ``policy="slot_shared"`` the network every slot shares (:mod:`policies.slot_policy`)."""
    import torch
    from gymnasium import spaces

    view = RouterObservation(slots, 1, 1.0, routes, route_bytes, features)
    routes_and_alignment = np.r_[np.full(slots, routes), len(Alignment)]
    return policy_class(policy)(view.space(), spaces.MultiDiscrete(routes_and_alignment),
                                lambda _: 0.0, net_arch=list(net_arch), activation_fn=torch.nn.Tanh)


def policy_class(kind: str) -> type:
    """The SB3 policy class of a router network ``kind`` (:data:`POLICY_KINDS`)."""
    if kind == MLP_POLICY:
        from stable_baselines3.common.policies import MultiInputActorCriticPolicy

        return MultiInputActorCriticPolicy
    if kind == SLOT_SHARED_POLICY:
        from policies.slot_policy import SlotSharedPolicy

        return SlotSharedPolicy
    raise ValueError(f"router policy must be one of {list(POLICY_KINDS)}; got {kind!r}")


class RouterCheckpointError(ZooError, ValueError):
    """A router checkpoint is corrupt, inconsistent with its card or stale; the message names the
    file. A :class:`~hydra_env.perception.zoo.ZooError` (and a ``ValueError``, as before)."""


class RouterCheckpointMissing(RouterCheckpointError, FileNotFoundError):
    """A router checkpoint file does not exist."""


class RouterEnvMismatch(RouterCheckpointError):
    """A router checkpoint was trained for other routes or observations than the env's."""


MAX_SLOTS = 64
"""Most slots a router card may ask for (the env's fixed-slot views are far smaller)."""
MAX_LAYERS, MAX_WIDTH = 8, 4096
"""Bounds on a card's ``net_arch`` (hidden layers, units per layer): a card cannot make the loader
build an unbounded network."""


def _paths(path: str | Path) -> tuple[Path, Path]:
    p = Path(path)
    stem = p.with_suffix("") if p.suffix in (".safetensors", ".json") else p
    return stem.with_name(stem.name + ".safetensors"), stem.with_name(stem.name + ".json")


def _state_bytes(policy: Any) -> bytes:
    """The policy's state dict as safetensors bytes."""
    from safetensors.torch import save

    return save({k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()})


def save_checkpoint(policy: Any, card: RouterCard, path: str | Path) -> tuple[Path, Path]:
    """Write ``<path>.safetensors`` (the policy's state dict) and ``<path>.json`` (the card plus
    ``weights_sha256`` and ``sha256``, the zoo's scheme: :data:`hydra_env.perception.zoo.CARD_SCHEME`)."""
    weights, meta = _paths(path)
    blob = _state_bytes(policy)
    payload = json.loads(json.dumps({**card.to_json(), "weights_sha256": hashlib.sha256(blob).hexdigest()}))
    payload["sha256"] = card_sha256(payload)
    weights.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(weights, blob)
    write_atomic(meta, (json.dumps(payload, indent=2) + "\n").encode("utf-8"))
    return weights, meta


def _read(path: Path) -> bytes:
    """The bytes of a checkpoint file; :class:`RouterCheckpointMissing` / :class:`RouterCheckpointError`."""
    if not path.exists():
        raise RouterCheckpointMissing(f"router checkpoint file {path} not found (train one: python -m policies.train_router)")
    try:
        return read_bytes(path, "router checkpoint file")
    except ZooError as exc:
        raise RouterCheckpointError(str(exc)) from None


def _field(raw: dict[str, Any], key: str, types: tuple[type, ...], path: Path) -> Any:
    """``raw[key]`` of one of ``types`` (a bool is not an int), else :class:`RouterCheckpointError`."""
    if key not in raw:
        raise RouterCheckpointError(f"router checkpoint card lacks {key!r}: {path}")
    value = raw[key]
    if not isinstance(value, types) or (isinstance(value, bool) and bool not in types):
        raise RouterCheckpointError(f"router checkpoint card field {key!r} must be "
                                    f"{' or '.join(t.__name__ for t in types)}; got {value!r:.80}: {path}")
    return value


def _ints(value: list[Any], key: str, low: int, high: int, path: Path) -> tuple[int, ...]:
    if not all(isinstance(n, int) and not isinstance(n, bool) and low <= n <= high for n in value):
        raise RouterCheckpointError(f"router checkpoint card field {key!r} must hold integers in [{low}, {high}]; "
                                    f"got {value!r:.80}: {path}")
    return tuple(value)


def _strs(value: list[Any], key: str, path: Path) -> tuple[str, ...]:
    if not all(isinstance(v, str) for v in value):
        raise RouterCheckpointError(f"router checkpoint card field {key!r} must hold strings; got {value!r:.80}: {path}")
    return tuple(value)


def _parse_card(raw: dict[str, Any], path: Path) -> RouterCard:
    """The card of JSON object ``raw`` (types and bounds checked), its features this hydra_env's."""
    slots = _field(raw, "slots", (int,), path)
    _ints([slots], "slots", 1, MAX_SLOTS, path)
    net_arch = _field(raw, "net_arch", (list,), path)
    if not 1 <= len(net_arch) <= MAX_LAYERS:
        raise RouterCheckpointError(f"router checkpoint card field 'net_arch' must have 1 to {MAX_LAYERS} layers; "
                                    f"got {net_arch!r:.80}: {path}")
    card = RouterCard(slots, _ints(net_arch, "net_arch", 1, MAX_WIDTH, path), _field(raw, "smoothing", (bool,), path),
                      _strs(_field(raw, "slot_features", (list,), path), "slot_features", path),
                      _strs(_field(raw, "ego_features", (list,), path), "ego_features", path),
                      _field(raw, "training", (dict,), path) if "training" in raw else {},
                      _field(raw, "results", (dict,), path) if "results" in raw else {},
                      _parse_env(raw, path), _parse_policy(raw, path))
    if card.slot_features not in FEATURE_SETS.values() or card.ego_features != EGO_FEATURES:
        sets = " or ".join(str(list(c)) for c in FEATURE_SETS.values())
        raise RouterCheckpointError(f"router checkpoint {path} was trained on features {list(card.slot_features)} + "
                                    f"{list(card.ego_features)}; this hydra_env computes {sets} + "
                                    f"{list(EGO_FEATURES)}: retrain it (python -m policies.train_router)")
    return card


def _parse_policy(raw: dict[str, Any], path: Path) -> str:
    """The card's network kind (one of :data:`POLICY_KINDS`): SB3's MLP when it names none."""
    if "policy" not in raw:
        return MLP_POLICY
    kind = _field(raw, "policy", (str,), path)
    if kind not in POLICY_KINDS:
        raise RouterCheckpointError(f"router checkpoint card field 'policy' must be one of {list(POLICY_KINDS)}; "
                                    f"got {kind!r:.80}: {path}")
    return kind


def _parse_env(raw: dict[str, Any], path: Path) -> dict[str, Any]:
    """The card's ``env`` (types and bounds checked), or :data:`PLAIN_ENV` when it has none."""
    if "env" not in raw:
        return dict(PLAIN_ENV)
    env = _field(raw, "env", (dict,), path)
    missing = sorted(set(PLAIN_ENV) - set(env))
    if missing:
        raise RouterCheckpointError(f"router checkpoint card field 'env' lacks {missing}: {path}")
    _ints([env["routes"]], "env.routes", len(Route), 64, path)
    codecs = _strs(_field(env, "feature_codecs", (list,), path), "env.feature_codecs", path)
    if len(codecs) != env["routes"] - len(Route):
        raise RouterCheckpointError(f"router checkpoint card: env.routes {env['routes']} must be 3 + "
                                    f"len(env.feature_codecs) ({len(codecs)}): {path}")
    _field(env, "observe_route_bytes", (bool,), path)
    _field(env, "comm_cost", (int, float), path)
    if env["link"] is not None:
        _field(env, "link", (dict,), path)
    return dict(env)


def _check_env(card: RouterCard, config: Any, where: str) -> None:
    """Refuse an env whose routes, codecs, observed route sizes or link presence differ from the card's."""
    have = env_signature(config)
    diffs = [f"{k} {card.env[k]!r} (env: {have[k]!r})" for k in ENFORCED if card.env[k] != have[k]]
    if (card.env["link"] is None) != (have["link"] is None):
        diffs.append(f"link {'none' if card.env['link'] is None else 'set'} (env: "
                     f"{'none' if have['link'] is None else 'set'})")
    if diffs:
        raise RouterEnvMismatch(f"router checkpoint {where} was trained for another env: {'; '.join(diffs)}. "
                                f"Play it on the env it was trained for (its card's 'env') or train one for this env "
                                f"(python -m policies.train_router)")


def _check_digests(raw: dict[str, Any], data: bytes, meta: Path, weights: Path) -> None:
    """The card's ``sha256`` must be its own digest and its ``weights_sha256`` the weights'."""
    signed = _field(raw, "sha256", (str,), meta)
    wanted = _field(raw, "weights_sha256", (str,), meta)
    digest = card_sha256(raw)
    if digest != signed:
        raise RouterCheckpointError(f"router checkpoint card was edited or is corrupt (sha256 {digest[:12]}..., "
                                    f"card says {signed[:12]}...): {meta}")
    digest = hashlib.sha256(data).hexdigest()
    if digest != wanted:
        raise RouterCheckpointError(f"router checkpoint weights are corrupt or replaced (sha256 {digest[:12]}..., "
                                    f"card says {wanted[:12]}...): {weights}")


def _tensors(data: bytes, weights: Path) -> dict[str, Any]:
    from safetensors.torch import load

    try:
        return load(data)
    except Exception as exc:  # safetensors header errors
        raise RouterCheckpointError(f"router checkpoint weights cannot be read ({exc}): {weights}") from None


def load_checkpoint(path: str | Path = DEFAULT_CHECKPOINT) -> tuple[Any, RouterCard]:
    """The SB3 policy (eval mode) and card of a checkpoint. Checked before anything is loaded:
    card fields and bounds, features, every tensor's name/shape/dtype against a policy built from
    the card, the card's sha256 over card + weights, finite weights; every fault a
    :class:`RouterCheckpointError` naming the file."""
    weights, meta = _paths(path)
    data, raw_bytes = _read(weights), _read(meta)
    try:
        raw = json.loads(raw_bytes.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise RouterCheckpointError(f"router checkpoint card is not valid JSON ({type(exc).__name__}): {meta}") from None
    if not isinstance(raw, dict):
        raise RouterCheckpointError(f"router checkpoint card must be a JSON object; got {type(raw).__name__}: {meta}")
    card = _parse_card(raw, meta)
    policy = build_policy(card.slots, card.net_arch, card.routes, card.route_bytes, card.features, card.policy)
    state = _tensors(data, weights)
    try:
        check_state_dict(policy.state_dict(), state, weights, error=RouterCheckpointError)
    except RouterCheckpointError as exc:
        kind = "" if card.policy == MLP_POLICY else f" ({card.policy})"
        raise RouterCheckpointError(f"router checkpoint {weights} does not fit a {card.slots}-slot router{kind} with "
                                    f"net_arch {list(card.net_arch)}: {exc}") from None
    _check_digests(raw, data, meta, weights)
    policy.load_state_dict(state, strict=True)
    policy.set_training_mode(False)
    return policy, card


def _route_name(action: int, codecs: tuple[str, ...]) -> str:
    """A route action's name: DROP, LATE, INTERMEDIATE or INTERMEDIATE:<codec spec>."""
    return Route(action).name if action < len(Route) else f"INTERMEDIATE:{codecs[action - len(Route)]}"


class LearnedRouter:
    """A trained router as a benchmark policy (see the module docstring)."""

    name = "learned"

    def __init__(self, path: str | Path | None = None, deterministic: bool = True) -> None:
        if not (path is None or isinstance(path, os.PathLike) or (isinstance(path, str) and path.strip())):
            raise ValueError(f"LearnedRouter: path must be None (the shipped router) or a non-empty str or path "
                             f"of a checkpoint; got {describe_value(path)}")
        deterministic = check_flag("LearnedRouter", "deterministic", deterministic)
        self.path = Path(path if path is not None else DEFAULT_CHECKPOINT)
        self.policy, self.card = load_checkpoint(self.path)
        self.slots = self.card.slots
        self.deterministic = deterministic
        self.assigner = SlotAssigner(self.slots)
        self.view: RouterObservation | None = None
        self._codecs: tuple[str, ...] = ()
        self._last: dict[str, Any] = {}

    @classmethod
    def load(cls, path: str | Path | None = None, deterministic: bool = True) -> LearnedRouter:
        """The router of checkpoint ``path`` (default: the shipped ``router-churn``)."""
        return cls(path, deterministic)

    def reset(self, env: Any) -> None:
        """Check the env is one the router was trained for (:class:`RouterEnvMismatch`), then start."""
        base = getattr(env, "unwrapped", env)
        _check_env(self.card, base.config, str(self.path))
        self.assigner.reset()
        self.view = RouterObservation.for_env(base, self.slots, self.card.features)
        self._codecs = tuple(base.config.feature_codecs)
        self._last = {}

    def observe(self, observations: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """Update the slots with this frame's live collaborators and build the router observation."""
        if self.view is None:
            raise RuntimeError("LearnedRouter.reset(env) must be called before act()")
        collaborators = {a: o for a, o in observations.items() if a != EGO}
        state = self.assigner.update(list(collaborators))
        return self.view.build(observations[EGO], collaborators, state)

    def act(self, observations: Mapping[str, Any], infos: Mapping[str, Any]) -> dict[str, Any]:  # noqa: ARG002
        return self._act_on(self.observe(observations))

    def _act_on(self, obs: dict[str, np.ndarray]) -> dict[str, Any]:
        """The env actions of router observation ``obs`` (this frame's, built by :meth:`observe`)."""
        action, _ = self.policy.predict(obs, deterministic=self.deterministic)
        return self._env_actions(np.asarray(action).reshape(-1))

    def _env_actions(self, action: np.ndarray) -> dict[str, Any]:
        """The env actions of the policy's ``action`` (route per slot, then the alignment)."""
        state = self.assigner.state
        actions: dict[str, Any] = {EGO: np.array([int(action[-1]), int(self.card.smoothing)], dtype=np.int64)}
        for i, agent in enumerate(state.occupants):
            if agent is not None:
                actions[agent] = int(action[i])
        for agent in state.overflow:
            actions[agent] = int(Route.DROP)
        self._last = {"routes": {a: _route_name(v, self._codecs) for a, v in actions.items() if a != EGO},
                      "alignment": Alignment(int(action[-1])).name}
        return actions

    def explain(self) -> dict[str, Any]:
        """Routes and alignment of the last step."""
        return dict(self._last)


class CommRouter(LearnedRouter):
    """The shipped router under links that cost (``policies/weights/router-comm``, issue 29): seven
    routes (the bench's codec routes), route sizes observed, trained with a price per Mbit."""

    name = "learned_comm"

    def __init__(self, path: str | Path | None = None, deterministic: bool = True) -> None:
        super().__init__(COMM_CHECKPOINT if path is None else path, deterministic)


class GuardRouter(LearnedRouter):
    """The shipped router trained with attackers and the misjudge cost (``policies/weights/router-attack``,
    issue 31; one network every slot shares): the ``"guard"`` view (plays on an env with ``observe_ray_evidence``); ``explain()["suspicion"]`` is its
    policy's probability of DROPping each collaborator, from which the bench draws its ROC.

    ``drop_threshold``: None plays the policy's most likely routes (or samples them when not
    ``deterministic``). A number ``t`` picks another operating point on that ROC, as the other
    guards' thresholds do: a collaborator is DROPped exactly when its P(DROP) >= ``t``. Below ``t``
    it is sent its most likely route other than DROP, but LATE where DROP was its most likely route:
    the map of a collaborator the policy suspects most is never fused (on held-out worlds, one
    perturber frame fused at feature level cost 0.015 AP, ``docs/attacks.md``). A deterministic rule;
    the alignment stays the policy's."""

    name = "learned_guard"

    def __init__(self, path: str | Path | None = None, deterministic: bool = True,
                 drop_threshold: float | None = None) -> None:
        super().__init__(ATTACK_CHECKPOINT if path is None else path, deterministic)
        if drop_threshold is not None:
            drop_threshold = check_number("GuardRouter", "drop_threshold", drop_threshold, 0.0, 1.0, low_open=True)
            if not self.deterministic:
                raise ValueError("GuardRouter: drop_threshold is a deterministic rule; it cannot be combined with "
                                 "deterministic=False")
        self.drop_threshold = drop_threshold

    def act(self, observations: Mapping[str, Any], infos: Mapping[str, Any]) -> dict[str, Any]:
        import torch

        tensor, _ = self.policy.obs_to_tensor(self.observe(observations))
        with torch.no_grad():  # one forward pass gives the action and the DROP probabilities
            dist = self.policy.get_distribution(tensor)
            action = dist.get_actions(deterministic=self.deterministic).cpu().numpy().reshape(-1)
        drop = [float(d.probs[0, int(Route.DROP)]) for d in dist.distribution[:self.slots]]
        if self.drop_threshold is not None:  # deterministic: action holds each slot's most likely route
            routes = action[:self.slots]
            suspect = routes == int(Route.DROP)  # a suspect under t gets its boxes only, never its map
            action[:self.slots] = np.where(np.asarray(drop) >= self.drop_threshold, int(Route.DROP),
                                           np.where(suspect, int(Route.LATE), routes))
        actions = self._env_actions(action)
        self._last["suspicion"] = {a: drop[i] for i, a in enumerate(self.assigner.state.occupants) if a is not None}
        return actions
