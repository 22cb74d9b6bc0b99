"""`CentralRouterEnv`: the benchmark as a single-agent Gymnasium env, one central router acting.

The router picks every slot's route and the ego's alignment in one ``MultiDiscrete`` action
``[route slot_0 .. route slot_{N-1}, alignment]`` (routes ``0 DROP, 1 LATE, 2 INTERMEDIATE``,
alignment ``0 NONE, 1 COALIGN, 2 AG_PGO``; smoothing is fixed at construction). It observes the
:class:`~hydra_env.env.router_features.RouterObservation` ``Dict`` (per-slot feature rows,
presence, ego features, ``action_mask``); the reward is the step's AP at the config's
``reward_iou`` (0.0 on frames without ground truth; ``info["reward_defined"]`` says which).
Episodes end by truncation when the sequence ends.

An action is ``slots + 1`` integers in 0..2 (an integer array, or integral floats as some RL
libraries emit; bools and fractions raise ``ValueError``). A route other than DROP for an *empty*
slot (its ``action_mask`` bits are 0): Gymnasium's contract is that every element of the
``MultiDiscrete`` action space is a valid action, and unmasked learners (SB3's PPO) sample such
actions, so by default the route is replaced by DROP and *reported*: ``info["masked_slots"]`` lists
the slots whose route was replaced (empty when none). ``strict_mask=True`` raises ``ValueError``
instead. ``features="relative"`` (issue 30) widens each slot row with the ego-relative columns of
:data:`~hydra_env.env.router_features.RELATIVE_FEATURES` (view overlap, boxes the ego lacks, the
matched boxes' centre offset); the default ``"basic"`` is today's observation. Observations are fresh copies each call; ``step`` before ``reset`` raises ``RuntimeError``.

``misjudge_cost=c`` (issue 31, a *training* signal, privileged) subtracts ``c`` from the reward for
every collaborator whose route misjudges it: a liar (``infos[a]["truth"]["attack"]``) not DROPped, or
an honest agent DROPped; ``info["misjudged"]`` counts them. The per-frame AP barely moves when one
collaborator of several lies, so a router trained on AP alone learns little about liars
(``docs/attacks.md``). The truth enters the reward only, never the observation, so a policy trained
with it plays on observations alone. The default 0.0 leaves the reward and info as they were.
Under links that cost (issue 29) the route count follows the base env's collaborator action space:
with ``EnvConfig.feature_codecs`` each slot has ``3 + len(feature_codecs)`` routes (``3 + i``:
INTERMEDIATE through codec ``i``), the observation gains ``route_kbit`` when the env observes route
sizes, the reward is the env's (AP less ``comm_cost`` per Mbit received) and ``info["comm"]`` holds
the frame's byte totals. An env without codecs or links is today's exactly.
Registered as ``hydra_env/CentralRouter-v0``:

    import gymnasium, hydra_env
    env = gymnasium.make("hydra_env/CentralRouter-v0", preset="churn", slots=4, pose_noise=0.4)
    vec = gymnasium.make_vec("hydra_env/CentralRouter-v0", num_envs=2, preset="latent")
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from hydra_env.core.checks import is_finite_real
from hydra_env.env.router_features import FEATURE_SETS, RouterObservation
from hydra_env.env.spaces import copy_tree
from hydra_env.env.types import EGO, Alignment, Route
from hydra_env.env.wrappers import FixedSlots, slot_name

__all__ = ["ENV_ID", "CentralRouterEnv"]

ENV_ID = "hydra_env/CentralRouter-v0"
"""Gymnasium id (registered by ``import hydra_env``)."""


def _comm_info(ego: dict[str, Any]) -> dict[str, Any]:
    """The frame's byte totals and codec choices, when the env has links / codec routes."""
    return {k: ego[k] for k in ("comm", "codecs") if k in ego}


class CentralRouterEnv(gym.Env):
    """One router for all collaborators (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, preset: str = "churn", slots: int = 4, pose_noise: float = 0.0, smoothing: bool = False,
                 render_mode: str | None = None, config: Any = None, source: Any = None, strict_mask: bool = False,
                 features: str = "basic", misjudge_cost: float = 0.0, **overrides: Any) -> None:
        from hydra_env.env.factory import make_parallel_env

        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None; got {render_mode!r}")
        for name, flag in (("smoothing", smoothing), ("strict_mask", strict_mask)):
            if not isinstance(flag, (bool, np.bool_)):
                raise ValueError(f"CentralRouterEnv: {name} must be a bool; got {flag!r}")
        if not isinstance(features, str) or features not in FEATURE_SETS:
            raise ValueError(f"CentralRouterEnv: features must be one of {sorted(FEATURE_SETS)}; got {features!r}")
        if not (is_finite_real(misjudge_cost) and misjudge_cost >= 0):
            raise ValueError(f"CentralRouterEnv: misjudge_cost must be a finite number >= 0; got {misjudge_cost!r}")
        self.render_mode = render_mode
        self.strict_mask = bool(strict_mask)
        base = make_parallel_env(  # a full config holds its own preset (pose_noise still must not be given)
            "latent" if config is not None else preset, pose_noise=pose_noise, render_mode=render_mode, config=config,
            source=source, **overrides)
        self.parallel = FixedSlots(base, slots)
        self.slots = slots
        self.smoothing = bool(smoothing)
        self.features = features
        self.misjudge_cost = float(misjudge_cost)
        self.view = RouterObservation.for_env(base, slots, features)
        self.routes = self.view.routes
        self.observation_space = self.view.space()
        self.action_space = spaces.MultiDiscrete(np.array([self.routes] * slots + [len(Alignment)], dtype=np.int64))
        self._obs: dict[str, np.ndarray] | None = None

    @property
    def base(self) -> Any:
        """The underlying :class:`~hydra_env.env.parallel_env.HydraParallelEnv`."""
        return self.parallel.env

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        self.base.check_reset(seed, options)  # raises before anything (Gymnasium's generator included) changes
        seed = None if seed is None else int(seed)  # Gymnasium's seeding takes python ints only
        super().reset(seed=seed)
        if seed is None and self._obs is None:  # first reset without a seed: draw from Gymnasium's generator
            seed = int(self.np_random.integers(2**31))
        obs, infos = self.parallel.reset(seed=seed, options=options)
        self._obs = self._observe(obs)
        return copy_tree(self._obs), {"frame": infos[EGO]["frame"], "slots": infos[EGO]["slots"]}

    def step(self, action: Any) -> tuple[dict, float, bool, bool, dict]:
        if self._obs is None:
            raise RuntimeError("step() called before reset(); call reset() first")
        if not self.parallel.agents:
            raise RuntimeError("step() called after the episode ended; call reset()")
        a = self._parse(action)  # raises before any change
        masked = [i for i, occupant in enumerate(self.parallel.state_slots.occupants)
                  if occupant is None and a[i] != Route.DROP]
        if masked and self.strict_mask:
            raise ValueError(f"action routes empty slots {masked} (action_mask allows only 0 DROP there); got "
                             f"{a.tolist()}")
        actions: dict[str, Any] = {EGO: np.array([int(a[-1]), int(self.smoothing)], dtype=np.int64)}
        for i in range(self.slots):
            actions[slot_name(i)] = int(Route.DROP) if i in masked else int(a[i])
        misjudged = self._misjudged(actions) if self.misjudge_cost else 0  # the truth of the frame acted on
        obs, rewards, _, truncations, infos = self.parallel.step(actions)
        ego = infos[EGO]
        info = {"ap": ego.get("ap"), "reward_defined": ego.get("reward_defined"), "routes": ego.get("routes"),
                "alignment": ego.get("alignment"), "frame": ego.get("frame"), "slots": ego.get("slots"),
                "masked_slots": masked, **_comm_info(ego)}
        reward = float(rewards[EGO])
        if self.misjudge_cost:
            info["misjudged"] = misjudged
            reward -= self.misjudge_cost * misjudged
        truncated = bool(truncations[EGO])
        if not truncated:
            self._obs = self._observe(obs)
        return copy_tree(self._obs), reward, False, truncated, info

    def _misjudged(self, actions: dict[str, Any]) -> int:
        """How many live collaborators ``actions`` misjudge: a liar not DROPped, an honest agent DROPped
        (privileged: the churn's truth of who attacks)."""
        live = self.base.churn.live
        return sum((live[agent].attack is not None) != (actions[slot_name(i)] == Route.DROP)
                   for i, agent in enumerate(self.parallel.state_slots.occupants) if agent is not None)

    def _parse(self, action: Any) -> np.ndarray:
        """``slots + 1`` integers, routes in 0..routes-1 and the alignment in 0..2 (integral floats
        accepted; bools, fractions, NaN refused)."""
        try:
            a = np.asarray(action)
        except Exception:  # noqa: BLE001
            a = np.asarray(None)
        has_bool = isinstance(action, (list, tuple)) and any(isinstance(v, (bool, np.bool_)) for v in action)
        integral = (a.shape == (self.slots + 1,) and np.issubdtype(a.dtype, np.number) and not has_bool
                    and not np.issubdtype(a.dtype, np.complexfloating)
                    and bool(np.all(np.isfinite(a)) and np.all(a == np.round(a))))
        if not integral:
            raise ValueError(f"action must be {self.slots + 1} integers [route per slot..., alignment]; got {action!r}")
        if np.any(a < 0) or np.any(a >= self.action_space.nvec):
            codecs = "".join(f" {len(Route) + i} INTERMEDIATE:{c}" for i, c in enumerate(self.base.config.feature_codecs))
            raise ValueError(f"action entries must be in 0..{self.routes - 1} for routes (0 DROP 1 LATE 2 INTERMEDIATE"
                             f"{codecs}), then 0..2 for the alignment (0 NONE 1 COALIGN 2 AG_PGO); got {a.tolist()}")
        return a.astype(np.int64)

    def _observe(self, obs: dict[str, Any]) -> dict[str, np.ndarray]:
        state = self.parallel.state_slots
        by_agent = {a: obs[slot_name(i)] for i, a in enumerate(state.occupants) if a is not None}
        return self.view.build(obs[EGO], by_agent, state)

    def render(self) -> np.ndarray | None:
        return self.parallel.render() if self.render_mode is not None else None

    def close(self) -> None:
        self.parallel.close()
