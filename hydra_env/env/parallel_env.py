"""``HydraParallelEnv``: heterogeneous collaborative perception as a PettingZoo ``ParallelEnv``.

| Import             | `from hydra_env import hydra_v0`                                              |
|--------------------|-------------------------------------------------------------------------------|
| Creation           | `hydra_v0.parallel_env(preset="latent")` = `hydra_env.parallel_env("latent")` |
| AEC                | `hydra_v0.env(...)` (`parallel_to_aec` + `OrderEnforcingWrapper`)             |
| Actions            | Discrete (collaborators), MultiDiscrete (ego)                                 |
| Parallel API       | Yes                                                                           |
| Manual Control     | No                                                                            |
| Agents             | `agents= ['ego', 'cav_000', 'cav_001', ...]` (the live ones; they churn)      |
| Agents             | 1 ego + up to `max_agents` (16); `latent`, `arch`: 3, `churn`: 1 + arrivals   |
| Action Shape       | ego `(2,)`; collaborator `()`                                                 |
| Action Values      | ego `[alignment 0..2, smoothing 0..1]`; collaborator route `0..2`             |
| Observation Shape  | `Dict` per agent: `(max_boxes, 8)` boxes + labels + mask, pose, ... (below)   |
| Observation Values | boxes, poses, features: reals; labels `0..2`; masks `{0, 1}`                  |
| Action Mask        | numpy int8: ego `(5,)` (3 alignment + 2 smoothing bits), collaborator `(3,)`  |
| Rewards            | the frame's AP at `reward_iou` (default 0.5), the same for every live agent   |
| State Shape        | `(3 + 15 * max_agents,)` float32 in [0, 1] (243 for 16 agents; below)         |

Each episode plays frames of one dataset sequence from the ego vehicle's point of view. Agents
join (bound to a CAV or RSU in communication range, with a kind drawn from the config: backbone,
domain, seed, pose noise) and leave (lifetime over or out of range); ids are fresh per episode
(``"ego"``, ``"cav_000"``, ...). Every frame each collaborator sends its feature map, its boxes and
its noisy pose.

**Observations.** Boxes are ``(max_boxes, 8)`` float32 rows ``x, y, z, l, w, h, yaw, score``
(highest score first, zero padded) with ``_labels`` ``(max_boxes,)`` (``0 vehicle, 1 pedestrian,
2 truck``) and ``_mask`` ``(max_boxes,)`` (1 for a real box):

- ego: ``detections`` (its own detector's boxes), ``num_collaborators`` (``Discrete(max_agents +
  1)``), ``action_mask`` (``MultiBinary(5)``, a numpy vector: 3 alignment bits, then 2 smoothing
  bits; Gymnasium's ``MultiDiscrete.sample(mask=...)`` wants a tuple of per-component masks, so the
  ego's action space, :class:`~hydra_env.env.spaces.EgoActionSpace`, splits the vector itself:
  ``env.action_space("ego").sample(mask=obs["ego"]["action_mask"])`` works;
  :func:`~hydra_env.env.spaces.split_ego_mask` gives the tuple for other code).
- collaborator: ``detections`` (the boxes it sends, its own frame), ``local_detections`` (B_pred:
  the ego's local decoding of its map), ``pose`` (its reported pose relative to the ego, ``x m, y m,
  yaw rad`` float32), ``architecture`` (the one it claims: index into ``ARCHITECTURES``),
  ``action_mask`` (``MultiBinary(3)``) and, with ``observe_features``, ``features`` (its map adapted
  to the ego's grid, ``(C, H, W)`` float32).

**Actions** apply to the frame last observed. A collaborator picks its route ``0 DROP, 1 LATE,
2 INTERMEDIATE``; the ego picks ``[alignment (0 NONE, 1 COALIGN, 2 AG_PGO), smoothing (0 off, 1
on)]``. The env then runs stage 1 (ego + INTERMEDIATE maps, through ``adapt`` when shapes differ,
warped with the reported poses, fused by the ego's fusion net), stage 2 (LATE boxes projected with
their poses, merged with stage 1's by rotated NMS or the ``stage2_merge`` operator of the config).

**Rewards.** The final boxes are scored with the frame's AP at ``reward_iou``, the same reward for
every live agent (0.0 for agents that joined this step, and for a frame without ground truth:
``infos["ego"]["reward_defined"]`` is False then). Nobody terminates except by leaving; every
agent is truncated when the episode's last frame has been acted on.

**State.** ``state()`` (``state_space``: a ``Box`` in [0, 1]) is one fixed-shape ``float32`` vector
of the frame last observed, for centralised critics: the ego block (its box count / ``max_boxes``,
live collaborators / ``max_agents``, step / last step), then 15 features per collaborator id of
``possible_agents`` (row ``i`` is ``cav_{i:03d}``; zeros while that id is not live): the summary
of its observation that learned routers read (``router_features.SLOT_FEATURES``: box counts and
mean scores, agreement of its boxes with the ego's local decoding of its map, distance, claimed
architecture, joined this step, steps since it joined). Nothing privileged; a fresh array each
call. Names of every entry: ``env.global_state.columns`` (layout: :mod:`hydra_env.env.state`).

**Seeding.** ``reset(seed=s)`` reseeds the env's generator and every possible agent's action and
observation space (from a stream apart, so the env's draws do not depend on it): two runs reset with
the same seed give identical observations, rewards, infos and ``space.sample()`` actions, agents
that arrive later included.

**Infos.** ``infos["ego"]`` has the frame, the step and, after a step, the per-class AP table of
the step at 0.3/0.5/0.7, the routes, the alignment and the pose-graph iterations (the step's
wall-clock timings are kept out of the infos, so that seeded runs are identical: they are on
``env.unwrapped.last_timings``, ms per phase);
``infos[a]["truth"]`` the privileged kind of each collaborator (``kind``, ``model``, ``domain``,
``entity``: the world id it is bound to, ``entity_type``, its true pose); ``env.accumulator`` the
episode's AP; ``env.last`` the last step's boxes and poses.

**Links.** With ``EnvConfig.link`` (a :class:`~hydra_env.comm.link.LinkConfig`; default None: free,
instant links and none of what follows) every message has a size, a delay and may be lost
(:mod:`hydra_env.env.links`): after a step, ``infos[a]["comm"]`` is ``{"bytes", "delay_frames",
"lost", "received"}`` for every collaborator that acted, ``infos["ego"]["comm"]`` the frame's
totals and ``env.comm_totals`` the episode's. A message ``d`` frames late is fused as the sender's
frame ``t - d`` (its boxes, map and reported pose of then; the ground truth stays frame ``t``'s); a
message not received contributes nothing, and its sender's pose filter does not step. The reward is
the AP minus ``EnvConfig.comm_cost`` per Mbit received. The links draw from a stream of their own
(seeded by ``reset(seed)``), so churn and pose noise are those of the same seed without a link.
Observations are unchanged: each still holds the ego's local decoding of the agent's current map,
which a real ego would only have after receiving it (documented in ``docs/design.md``).

**Arguments.** ``hydra_env.parallel_env(preset="latent", pose_noise=0.0, seed=None,
render_mode=None, config=None, source=None, **overrides)``: ``preset`` picks the agents (see
:func:`hydra_env.parallel_env`), ``pose_noise`` the paper's sigma on every reported pose, ``seed``
the first reset, ``render_mode`` ``"rgb_array"`` or ``"human"``, ``config`` a full
:class:`~hydra_env.config.EnvConfig` instead of preset and overrides (``max_agents``, ``max_boxes``,
``reward_iou``, ``eval_range``, ``comm_range``, ``episode_length``, ``observe_features``, ...),
``source`` another :class:`~hydra_env.data.frame.FrameSource` (e.g. a ``DiskDataset``).
``HydraParallelEnv(config, source, render_mode, seed)`` takes the same directly.

**Validation.** Invalid actions raise ``ValueError`` (naming agent and value) before anything
changes: an ego action is two ints (a bool such as ``[0, True]`` is refused, not read as 1), a
route one int. ``reset`` takes ``seed`` (None or an int >= 0) and ``options`` (None or a dict whose
only key is ``"sequence"``, an int index); anything else raises ``ValueError`` before the env
changes (the one exception: PettingZoo's API test probes ``options={"options": 1}``, which is
ignored), and ``step`` before the first ``reset`` raises ``RuntimeError`` saying so.

Nothing returned aliases the env's state: observations and infos are fresh copies every call
(``features`` too: a writeable ``float32`` copy of the cached map), so a caller may modify them in
place; ``env.last`` (the last step's boxes and poses, for rendering and analysis) holds read-only
arrays (``writeable=False``). Construction checks every collaborator's effective domain (its
``AgentSpec.domain``, else its model's training domain) and the ego's against the frame source's
domains, so a config that builds never fails mid-episode on a missing scan.

AG-PGO holds each LATE agent's pose to its report with a prior of the agent's nominal localisation
accuracy (its ``PoseNoise`` std, the same figure the pose smoother uses) when
``EnvConfig.agpgo_prior`` is on (default): an extension beyond the paper, so that weak or biased
anchors cannot pull an exact pose away; ``agpgo_prior=False`` runs the paper's AG-PGO. With
``EnvConfig.agpgo_intermediate`` (default on, also an extension) the AG_PGO action first aligns
each INTERMEDIATE agent's own boxes to the ego's detector boxes (same prior) and warps its map with
the corrected pose; LATE agents are then aligned to stage 1 as in the paper. Both off is the
paper's operator.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from types import MappingProxyType
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from hydra_env.comm.codecs import Codec, Dense, codec_from_spec
from hydra_env.core.plugins import is_plugin_model
from hydra_env.config import EnvConfig
from hydra_env.core.checks import is_int, seed_error
from hydra_env.core.detections import Detections
from hydra_env.data.frame import Frame, FrameSource
from hydra_env.data.synthetic import SyntheticDataset
from hydra_env.collab.occupancy import evidence_cells
from hydra_env.env.attacks import pose_lie, replayed_index
from hydra_env.env.churn import Churn
from hydra_env.env.links import CommTotals, EnvLinks, Transmission, message_size
from hydra_env.env.messages import Member, MessageCache, cache_for_config, message_cache_settings
from hydra_env.env.pipeline import FusionPipeline, FusionRequest, PhaseTimer, PoseFilters, Routed
from hydra_env.env.reward import GroundTruth, StepScore, ground_truth, score_step
from hydra_env.env.spaces import (EGO_MASK_SIZE, SMOOTHING_CHOICES, action_space_collaborator, action_space_ego,
                                  architecture_index, copy_tree, observation_space_collaborator, observation_space_ego,
                                  pack_detections)
from hydra_env.env.state import GlobalState
from hydra_env.env.types import EGO, EGO_INDEX, Alignment, Collaborator, Message, Route
from hydra_env.geometry.transforms import se2_relative, wrap_angle
from hydra_env.metrics import DetectionAccumulator
from hydra_env.perception.device import check_on_device
from hydra_env.runtime import tune_allocator

__all__ = ["RESET_OPTIONS", "HydraParallelEnv", "StepResult"]

RESET_OPTIONS: tuple[str, ...] = ("sequence",)
"""Keys ``reset(options=...)`` accepts (``"sequence"``: the index of the sequence to play)."""
_SIGNATURE_PROBE = {"options": 1}
"""The one foreign ``options`` value tolerated (and ignored): PettingZoo's ``parallel_api_test``
calls ``reset(seed=0, options={"options": 1})`` to check that ``reset`` takes options."""


@dataclass
class StepResult:
    """What the last ``step`` computed (rendering and analysis read it)."""

    stage1: Detections
    final: Detections
    gt: GroundTruth
    score: StepScore
    routes: dict[str, Route]
    reported: dict[str, np.ndarray]  # agent -> reported pose in the ego frame
    true: dict[str, np.ndarray]  # agent -> true pose in the ego frame
    used: dict[str, np.ndarray] = field(default_factory=dict)  # agent -> pose the fusion used (after alignment)
    alignment: Alignment = Alignment.NONE
    smoothing: bool = False
    iterations: dict[str, int] = field(default_factory=dict)  # pose-graph iterations per operator
    timings_ms: dict[str, float] = field(default_factory=dict)
    comm: Transmission | None = None  # under links: each message's bytes, delay and fate
    codecs: dict[str, str] = field(default_factory=dict)  # agent -> the feature_codecs spec its map went through


class HydraParallelEnv(ParallelEnv):
    """The benchmark environment (see the module docstring). Build it with
    :func:`hydra_env.parallel_env`, or directly from an :class:`EnvConfig` (and optionally a frame
    source, e.g. a ``DiskDataset``, instead of the config's generated dataset)."""

    metadata = {"render_modes": ["rgb_array", "human"], "name": "hydra_v0", "is_parallelizable": True,
                "render_fps": 10}

    def __init__(self, config: EnvConfig | None = None, source: FrameSource | None = None,
                 render_mode: str | None = None, seed: int | None = None, messages: MessageCache | None = None) -> None:
        tune_allocator()  # the detectors' speed-up (hydra_env/runtime.py); once per process
        _check_arguments(config, source, render_mode, seed)
        self.config = config if config is not None else EnvConfig()
        self.render_mode = render_mode
        if source is None and messages is not None:  # the shared cache's frames, if they are the config's world
            if isinstance(messages.source, SyntheticDataset) and messages.source.config != self.config.dataset:
                raise ValueError("HydraParallelEnv: the shared message cache generates another world than "
                                 "EnvConfig.dataset (pass the same DatasetConfig, or source=)")
            source = messages.source
        self.source = source if source is not None else SyntheticDataset(self.config.dataset)
        if source is not None:
            _check_source_sizes(self.config, source)
        self.messages = messages if messages is not None else cache_for_config(self.config, self.source)
        _check_shared_messages(self.messages, self.config, self.source)
        ego = self.messages.ego_info
        self.ego_domain = ego.domain
        self._check_domains()  # also fails now on an unknown model
        self.route_codecs: tuple[Codec, ...] = tuple(codec_from_spec(s) for s in self.config.feature_codecs)
        if self.config.feature_aligners and any(c.needs_confidence for c in self.route_codecs):
            raise ValueError(f"EnvConfig.feature_codecs {self.config.feature_codecs}: a sparse codec picks cells by the "
                             "sender's own head on its own grid, which an aligned sender (feature_aligners) does not send")
        if any(c.needs_confidence for c in self.route_codecs):  # a sparse codec thresholds the sender's confidence
            for spec in (*self.config.churn.initial, *self.config.churn.mix):
                if is_plugin_model(spec.model):  # loaded already; zoo detectors all have one and load when they join
                    self.messages.confidence_of(spec.model)  # refuses a plug-in without one, now
        n_routes = len(Route) + len(self.route_codecs)
        pool = [f"cav_{i:03d}" for i in range(self.config.max_agents)]
        self.possible_agents = [EGO, *pool]
        self.agents: list[str] = []
        self.churn = Churn(self.config.churn, self.config.comm_range, pool, ego, self.messages.model_info)
        self.accumulator = DetectionAccumulator()
        k = self.config.max_boxes
        grid = ego.feature_grid
        feature_shape = (ego.feature_channels, grid.ny, grid.nx) if self.config.observe_features else None
        cells = evidence_cells(self.config.eval_range) if self.config.observe_ray_evidence else None
        self._obs_spaces: dict[str, spaces.Space] = {EGO: observation_space_ego(k, self.config.max_agents, cells)}
        self._act_spaces: dict[str, spaces.Space] = {EGO: action_space_ego()}
        for a in pool:
            self._obs_spaces[a] = observation_space_collaborator(k, feature_shape, n_routes, self.config.observe_route_bytes)
            self._act_spaces[a] = action_space_collaborator(n_routes)
        self.global_state = GlobalState(self.possible_agents, k, self.config.max_agents,
                                         float(self.config.comm_range), self.config.frames_per_episode)
        self._state_cache: np.ndarray | None = None  # state() of the frame last observed, built on demand
        self._rng = np.random.default_rng(seed)  # reset(seed=...) reseeds
        self._sequence = 0
        self._start = 0
        self._step = 0
        self._reported: dict[str, np.ndarray] = {}  # agent -> reported world pose of the frame last observed
        self._last_obs: dict[str, Any] = {}
        self._last_privileged: dict[str, dict[str, Any]] = {}
        self.pose_filters = PoseFilters()  # one Kalman filter per live collaborator (the fusion's state)
        self.pipeline = FusionPipeline(self.messages, self.config)
        self.links = EnvLinks(self.config.link, seed) if self.config.link is not None else None
        self.last: StepResult | None = None
        self._viewer: Any = None
        self._was_reset = False

    def _check_domains(self) -> None:
        """Every agent's effective domain (explicit, else its model's training domain; the ego's
        model's for the ego) is one the frame source scans: else ``ValueError`` now, not a
        ``KeyError`` at the step where such an agent first joins."""
        available = tuple(self.source.config.domains)
        needs: list[tuple[str, str]] = []  # (who, domain) of every agent the source cannot scan
        if self.ego_domain not in available:
            needs.append((f"ego_model {self.config.ego_model!r} (its training domain)", self.ego_domain))
        churn = self.config.churn
        for where, specs in (("churn.initial", churn.initial), ("churn.mix", churn.mix)):
            for spec in specs:
                domain = spec.domain or self.messages.model_info(spec.model).domain
                if domain not in available:
                    how = "its AgentSpec.domain" if spec.domain else "its model's default domain"
                    needs.append((f"{where} {spec.model!r} ({how})", domain))
        for spec in (*churn.initial, *churn.mix):  # a CPU-only model is refused now, not when it first joins
            if not is_plugin_model(spec.model):  # a plug-in's maps were checked on the env's device as it loaded
                check_on_device(self.messages.model_info(spec.model).arch, spec.model, self.messages.device)
        self._has_attackers = any(spec.attack is not None for spec in (*churn.initial, *churn.mix))
        for where, specs in (("churn.initial", churn.initial), ("churn.mix", churn.mix)):
            for spec in specs:  # a map attack needs a sent map: an aligner that encodes the scan itself has none
                aligner = self.messages.aligners.get(spec.model)
                if spec.attack is not None and spec.attack.attacks_map and aligner is not None and aligner.encoder is not None:
                    raise ValueError(f"EnvConfig: {where} {spec.model!r} attacks its map ({spec.attack.kind!r}), but its "
                                     "feature aligner encodes the scan itself, so it sends no map to attack; set "
                                     "Attack(feature_attack=False) or drop the aligner")
        if needs:
            listed = "; ".join(f"{who} runs on {domain!r}" for who, domain in needs)
            wanted = tuple(dict.fromkeys((*available, *(domain for _, domain in needs))))
            raise ValueError(f"EnvConfig: agents need domains the frame source does not scan (it scans {available}): "
                             f"{listed}. Add them to DatasetConfig.domains (e.g. domains={wanted}) or give each "
                             f"AgentSpec a domain the source scans")

    # -- spaces -----------------------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Space:
        """The observation space of ``agent`` (``KeyError`` for an id outside ``possible_agents``)."""
        try:
            return self._obs_spaces[agent]
        except KeyError:
            raise KeyError(f"unknown agent {agent!r}; possible agents are 'ego' and cav_000..") from None

    def action_space(self, agent: str) -> spaces.Space:
        """The action space of ``agent`` (``KeyError`` for an id outside ``possible_agents``)."""
        try:
            return self._act_spaces[agent]
        except KeyError:
            raise KeyError(f"unknown agent {agent!r}; possible agents are 'ego' and cav_000..") from None

    # -- state ------------------------------------------------------------------------------
    @property
    def frame_index(self) -> int:
        """Index (in its sequence) of the frame last observed."""
        return self._start + self._step

    @property
    def sequence(self) -> int:
        """Index of the sequence the episode plays."""
        return self._sequence

    @property
    def collaborators(self) -> Mapping[str, Collaborator]:
        """The live collaborators (privileged: their true kinds), as a read-only mapping of copies:
        changing one (its model, domain or pose-noise generator) leaves the env's play as it was."""
        return MappingProxyType({a: copy.deepcopy(c) for a, c in self.churn.live.items()})

    @property
    def last_timings(self) -> dict[str, float]:
        """Wall time (ms) per phase of the last ``step`` (``stage1``, ``stage2``, ``score``,
        ``step_total``, and the aligners that ran): a fresh dict, empty before the first step.
        Kept out of the infos so that seeded runs give identical infos."""
        return {} if self.last is None else dict(self.last.timings_ms)

    @property
    def state_space(self) -> spaces.Box:
        """The ``Box`` of :meth:`state` (layout: :class:`hydra_env.env.state.GlobalState`)."""
        return self.global_state.space

    def state(self) -> np.ndarray:
        """The global state of the frame last observed (module docstring), for centralised critics:
        a fresh ``float32`` vector of fixed shape ``state_space.shape``, nothing privileged."""
        if not self._was_reset:
            raise RuntimeError("state() called before the first reset(); call reset() first")
        if self._state_cache is None:
            self._state_cache = self.global_state.build(self._last_obs, self.churn.live, self._step)
        return self._state_cache.copy()

    def collaborator_poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Each live collaborator's ``(true, reported)`` pose ``(x, y, yaw)`` in the ego frame at the
        frame last observed (privileged: the true pose). ``render`` draws them before the first step."""
        frame = self._frame()
        return {a: (self._relative_true(a, frame), self._relative_reported(a, frame)) for a in self.churn.live}

    def check_reset(self, seed: Any = None, options: Any = None) -> int | None:
        """Validate ``reset``'s arguments without changing anything: ``ValueError`` naming the
        argument and value, else the requested sequence (None: drawn). Wrappers call it before
        touching their own state."""
        problem = seed_error("reset: seed", seed)
        if problem:
            raise ValueError(problem)
        if options is None:
            return None
        if not isinstance(options, Mapping):
            raise ValueError(f"reset: options must be None or a dict; got {options!r} ({type(options).__name__})")
        unknown = sorted(str(k) for k in options if k not in RESET_OPTIONS)
        if unknown and dict(options) != _SIGNATURE_PROBE:
            raise ValueError(f"reset: unknown options {unknown}; valid keys: {list(RESET_OPTIONS)}")
        if "sequence" not in options:
            return None
        s, n = options["sequence"], self.source.num_sequences
        if not is_int(s) or not 0 <= s < n:
            raise ValueError(f"reset: options['sequence'] must be an int in [0, {n}); got {s!r}")
        return int(s)

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Start an episode (see the module docstring); the observations and infos of its first frame."""
        sequence = self.check_reset(seed, options)  # raises before any change
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            self._seed_spaces(seed)
        if self.links is not None:
            self.links.reset(seed)
        self._sequence = sequence if sequence is not None else self._draw_sequence()
        length = self.source.sequence_length(self._sequence)  # recorded sequences differ in length
        self._start = int(self._rng.integers(0, length - self.config.frames_per_episode + 1))
        self._step = 0
        self._clear_episode()
        frame = self._frame()
        self.churn.join_initial(frame, self._rng)
        obs, infos = self._enter_frame(frame)
        self._was_reset = True
        return copy_tree(obs), copy_tree(infos)

    def _seed_spaces(self, seed: int) -> None:
        """Seed every possible agent's observation and action space from ``seed`` (a stream apart
        from the env's generator, which stays untouched): ``space.sample()`` is then the same in two
        runs reset with the same seed, for agents that arrive later too (PettingZoo's seed test)."""
        agents = self.possible_agents
        seeds = np.random.SeedSequence(seed).generate_state(2 * len(agents), dtype=np.uint32)
        for i, a in enumerate(agents):
            self._act_spaces[a].seed(int(seeds[2 * i]))
            self._obs_spaces[a].seed(int(seeds[2 * i + 1]))

    def _draw_sequence(self) -> int:
        """A sequence drawn uniformly from ``config.sequences`` (default: all of the source's)."""
        cfg = self.config
        sequences = cfg.sequences if cfg.sequences is not None else range(self.source.num_sequences)
        return int(sequences[int(self._rng.integers(len(sequences)))])

    def _clear_episode(self) -> None:
        """Forget the previous episode: its AP, agents, last step and pose filters."""
        self.accumulator.reset()
        self.churn.reset()
        self.last = None
        self._last_privileged = {}
        self.pose_filters.clear()

    # -- step -------------------------------------------------------------------------------
    def check_actions(self, actions: Mapping[str, Any]) -> None:
        """Raise what :meth:`step` would raise for ``actions``, changing nothing (a batch of envs checks
        every env's actions before stepping any: :mod:`hydra_env.env.parallel_vector`)."""
        if not self._was_reset:
            raise RuntimeError("step() called before the first reset(); call reset() first")
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset()")
        self._parse_actions(actions)

    def step(self, actions: Mapping[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """Act on the frame last observed, score it and observe the next one (module docstring)."""
        if not self._was_reset:
            raise RuntimeError("step() called before the first reset(); call reset() first")
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset()")
        routes, alignment, smoothing, codecs = self._parse_actions(actions)  # raises before any change
        frame = self._frame()  # the frame acted on, looked up once and passed down
        result = self._fuse_and_score(frame, routes, alignment, smoothing, codecs)
        self.last = _read_only_result(result)
        acting = list(self.agents)
        rewards = dict.fromkeys(acting, self._reward(result))
        terminations = dict.fromkeys(acting, False)
        ego_info = self._ego_step_info(result)
        comm = {} if result.comm is None else {a: {"comm": r.as_info()} for a, r in result.comm.records.items()}
        if self._step + 1 >= self.config.frames_per_episode:  # the sequence ends: truncation for all
            return self._end_episode(frame, acting, rewards, terminations, ego_info, comm)
        return self._next_frame(acting, rewards, terminations, ego_info, comm)

    def _reward(self, result: StepResult) -> float:
        """The step's AP reward, less ``comm_cost`` per Mbit received when links cost."""
        if result.comm is None or self.config.comm_cost == 0:
            return result.score.reward
        return result.score.reward - self.config.comm_cost * result.comm.frame.mbit_received

    def _end_episode(self, frame: Frame, acting: list[str], rewards: dict[str, float], terminations: dict[str, bool],
                     ego_info: dict[str, Any], comm: dict[str, dict]) -> tuple[dict, dict, dict, dict, dict]:
        """The last step's returns: every agent truncated, observing the frame it acted on."""
        truncations = dict.fromkeys(acting, True)
        obs = {a: self._last_obs[a] for a in acting}
        infos = {a: self._agent_info(a, frame) for a in acting}
        infos[EGO].update(ego_info)
        for a, extra in comm.items():
            infos[a].update(extra)
        self.agents = []
        return copy_tree(obs), rewards, terminations, truncations, copy_tree(infos)

    def _next_frame(self, acting: list[str], rewards: dict[str, float], terminations: dict[str, bool],
                    ego_info: dict[str, Any], comm: dict[str, dict]) -> tuple[dict, dict, dict, dict, dict]:
        """Advance to the next frame: departures, arrivals, then the returns of a step."""
        truncations = dict.fromkeys(acting, False)
        self._step += 1
        frame = self._frame()  # the next frame
        gone = self.churn.departures(frame, self._step)
        departed_obs = {a: self._last_obs[a] for a in gone}
        departed_info = {a: {"truth": self._last_privileged.get(a, {}), "left": True} for a in gone}
        for a in gone:
            self.pose_filters.forget(a)
            if self.links is not None:
                self.links.forget(a)
            terminations[a] = True
        for c in self.churn.arrivals(frame, self._step, self._rng):
            rewards[c.agent_id] = 0.0
            terminations[c.agent_id] = False
            truncations[c.agent_id] = False
        obs, infos = self._enter_frame(frame)
        infos[EGO].update(ego_info)
        obs = {**obs, **departed_obs}
        infos.update(departed_info)
        for a, extra in comm.items():
            infos[a].update(extra)
        return copy_tree(obs), rewards, terminations, truncations, copy_tree(infos)

    def _enter_frame(self, frame: Frame) -> tuple[dict[str, Any], dict[str, Any]]:
        """Live agents, reported poses, observations and infos of frame ``frame`` just entered."""
        self.agents = [EGO, *self.churn.live]
        self._draw_reported_poses(frame)
        self._last_obs = self._observe(frame)
        self._state_cache = None
        infos = {a: self._agent_info(a, frame) for a in self.agents}
        return self._last_obs, infos

    def _parse_actions(self, actions: Mapping[str, Any]) -> tuple[dict[str, Route], Alignment, bool, dict[str, Codec]]:
        """Validate the whole action dict; nothing changes before this returns. Route actions from 3
        on are INTERMEDIATE through ``feature_codecs`` (the codec of each agent that chose one)."""
        if not isinstance(actions, Mapping):
            raise ValueError(f"actions must be a dict {{agent: action}}; got {type(actions).__name__}")
        live = set(self.agents)
        unknown = sorted(str(a) for a in actions if a not in live)
        if unknown:
            dead = [a for a in unknown if a in self.possible_agents]
            raise ValueError(f"actions for agents that are not live: {unknown}"
                             + (f" ({dead} already left or never joined)" if dead else "")
                             + f"; live agents: {self.agents}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"missing actions for live agents {missing}")
        n, what = len(Route) + len(self.route_codecs), "route (0 DROP, 1 LATE, 2 INTERMEDIATE"
        what += "".join(f", {len(Route) + i} INTERMEDIATE {s}" for i, s in enumerate(self.config.feature_codecs)) + ")"
        chosen = {a: _discrete(a, actions[a], n, what) for a in self.agents if a != EGO}
        alignment, smoothing = _ego_action(actions[EGO])
        routes = {a: Route(min(v, Route.INTERMEDIATE)) for a, v in chosen.items()}
        codecs = {a: self.route_codecs[v - len(Route)] for a, v in chosen.items() if v >= len(Route)}
        return routes, alignment, bool(smoothing), codecs

    # -- fusion -----------------------------------------------------------------------------
    def _fuse_and_score(self, frame: Frame, routes: dict[str, Route], alignment: Alignment,
                        smoothing: bool, codecs: Mapping[str, Codec] | None = None) -> StepResult:
        """The fusion pipeline (:mod:`hydra_env.env.pipeline`) on the frame acted on, then its score."""
        t0 = time.perf_counter()
        codecs = dict(codecs or {})
        sent = None
        if self.links is not None:
            sizes = {a: self._message_bytes(a, frame, r, codecs.get(a)) for a, r in routes.items()}
            own = {a: c.link for a, c in self.churn.live.items() if c.link is not None}
            sent = self.links.transmit(self._step, sizes, own)
        request = self._fusion_request(frame, routes, alignment, smoothing, sent, codecs)
        fused = self.pipeline.run(request, self.pose_filters)
        timer = PhaseTimer()
        with timer.phase("score"):
            gt = self._ground_truth(frame)
            score = score_step(fused.final, gt, self.config.reward_iou, self.accumulator)
        reported = {a: routed.reported for a, routed in request.agents.items()}
        true = {a: self._relative_true(a, frame) for a in routes}
        timings = {**fused.timings_ms, **timer.ms, "step_total": (time.perf_counter() - t0) * 1e3}
        return StepResult(fused.stage1, fused.final, gt, score, routes, reported, true, fused.used, alignment, smoothing,
                          fused.iterations, timings, sent, self._codec_names(codecs))

    def _codec_names(self, codecs: Mapping[str, Codec]) -> dict[str, str]:
        """Agent -> the ``feature_codecs`` spec of the codec it chose."""
        spec = dict(zip(self.route_codecs, self.config.feature_codecs))
        return {a: spec[c] for a, c in codecs.items()}

    def _message_bytes(self, agent: str, frame: Frame, route: Route, codec: Codec | None) -> int:
        """Bytes of ``agent``'s message of ``frame`` on ``route`` (through ``codec`` if INTERMEDIATE):
        an aligned sender's dense map is in the ego's grid, a lossy codec's payload as encoded."""
        message = self._message(agent, frame)
        if route != Route.INTERMEDIATE:
            return message_size(route, message)
        model = self.churn.live[agent].model
        if codec is not None:
            now = self._routed(agent, frame, None)
            index = self.frame_index if now.index is None else now.index
            payload = self.messages.payload_bytes(self._sequence, index, *now.member, codec, attack=now.attack)
        elif model in self.messages.aligners:
            ego = self.messages.ego_info
            payload = Dense().payload_bytes((ego.feature_channels, ego.feature_grid.ny, ego.feature_grid.nx))
        else:
            payload = None
        return message_size(route, message, payload)

    def _fusion_request(self, frame: Frame, routes: dict[str, Route], alignment: Alignment,
                        smoothing: bool, sent: Transmission | None = None,
                        codecs: Mapping[str, Codec] | None = None) -> FusionRequest:
        """What the pipeline needs of this step: each routed agent's message key, reported pose (ego
        frame) and nominal accuracy, with the actions; a lossy codec its map goes through; under links
        (``sent``), a late message's frame and pose of then, and the messages not received as DROP
        without a report (``silent``)."""
        codecs = codecs or {}
        if sent is None:
            agents = {a: self._routed(a, frame, None) for a in routes}
            agents.update({a: replace(agents[a], codec=c) for a, c in codecs.items()})
            return FusionRequest(self._sequence, self.frame_index, frame, self.ego_domain, routes, agents, alignment,
                                 smoothing)
        agents = {a: self._routed(a, frame, sent.records[a].step) for a in routes}
        agents.update({a: replace(agents[a], codec=c) for a, c in codecs.items()})
        silent = frozenset(a for a, r in routes.items() if r != Route.DROP and not sent.records[a].received)
        fused_routes = {a: Route.DROP if a in silent else r for a, r in routes.items()}
        return FusionRequest(self._sequence, self.frame_index, frame, self.ego_domain, fused_routes, agents, alignment,
                             smoothing, silent)

    def _routed(self, agent: str, frame: Frame, step: int | None) -> Routed:
        """``agent`` as the pipeline sees it when its message is the one sent at episode step ``step``
        (None or this step: the current one; a replayer's carries an older frame)."""
        c = self.churn.live[agent]
        attack = c.attack if c.attack is not None and c.attack.changes_message else None  # type: ignore[attr-defined]
        if c.attack is not None and c.attack.kind == "replay":  # type: ignore[attr-defined]
            return self._replayed(agent, frame, self._step if step is None else step)
        if step is None or step == self._step:
            return Routed(self._member(agent, frame), self._relative_reported(agent, frame), self._nominal_std(agent),
                          attack=attack)
        index = self._start + step
        then = self.messages.frame(self._sequence, index)
        member = (then.agent_index(c.world_id), c.model, c.domain)
        reported = se2_relative(frame.agent_poses[EGO_INDEX], self.links.reports[agent][step])
        return Routed(member, reported, self._nominal_std(agent), index, attack=attack)

    def _replayed(self, agent: str, frame: Frame, step: int) -> Routed:
        """A replayer's message sent at episode step ``step``: that of ``lag`` steps before (at most back
        to its join), at the pose it had then plus the pose noise of its report at ``step``."""
        c = self.churn.live[agent]
        old = replayed_index(c.attack, step, c.joined_step)  # type: ignore[arg-type]
        now = frame if step == self._step else self.messages.frame(self._sequence, self._start + step)
        report = self._reported[agent] if step == self._step else self.links.reports[agent][step]
        noise = report - now.agent_poses[now.agent_index(c.world_id)]
        then = self.messages.frame(self._sequence, self._start + old)
        i = then.agent_index(c.world_id)
        world = then.agent_poses[i] + noise
        world[2] = wrap_angle(world[2])
        index = None if old == self._step else self._start + old
        return Routed((i, c.model, c.domain), se2_relative(frame.agent_poses[EGO_INDEX], world),
                      self._nominal_std(agent), index)

    # -- poses ------------------------------------------------------------------------------
    def _nominal_std(self, agent: str) -> np.ndarray:
        """``(x m, y m, yaw rad)`` std the agent's localisation claims for its reported pose: its
        ``PoseNoise`` (what the smoother's report covariance and AG-PGO's prior are built from)."""
        noise = self.churn.live[agent].noise_state.noise
        return np.array([noise.pos_std, noise.pos_std, np.deg2rad(noise.rot_std)])

    def _draw_reported_poses(self, frame: Frame) -> None:
        """Every live collaborator's reported world pose of frame ``frame``: true pose + its noise."""
        self._reported = {}
        for a, c in self.churn.live.items():
            pose = frame.agent_poses[self._agent_index(a, frame)] + c.noise_state.sample()
            lie = pose_lie(c.attack)  # type: ignore[arg-type]
            if lie is not None:
                pose = pose + lie
            pose[2] = wrap_angle(pose[2])
            self._reported[a] = pose
        if self.links is not None:
            self.links.record_reports(self._step, self._reported)

    def _relative_reported(self, agent: str, frame: Frame) -> np.ndarray:
        """``agent``'s reported pose in the ego frame of ``frame``."""
        return se2_relative(frame.agent_poses[EGO_INDEX], self._reported[agent])

    def _relative_true(self, agent: str, frame: Frame) -> np.ndarray:
        """``agent``'s true pose in the ego frame of ``frame``."""
        return se2_relative(frame.agent_poses[EGO_INDEX], frame.agent_poses[self._agent_index(agent, frame)])

    # -- observation ------------------------------------------------------------------------
    def _frame(self) -> Frame:
        """Objects, agents and true poses of the frame last observed (from the message cache)."""
        return self.messages.frame(self._sequence, self.frame_index)

    def _agent_index(self, agent: str, frame: Frame) -> int:
        """Row of ``agent``'s world entity in ``frame``'s agent arrays."""
        return frame.agent_index(self.churn.live[agent].world_id)

    def _member(self, agent: str, frame: Frame) -> Member:
        """``(agent index, model, domain)``: how the message cache names ``agent``'s message."""
        c = self.churn.live[agent]
        return self._agent_index(agent, frame), c.model, c.domain

    def _message(self, agent: str, frame: Frame) -> Message:
        """The message ``agent`` sends at the frame last observed (an attacker's as it sends it)."""
        now = self._routed(agent, frame, None)
        index = self.frame_index if now.index is None else now.index
        return self.messages.message(self._sequence, index, *now.member, attack=now.attack)

    def _ground_truth(self, frame: Frame) -> GroundTruth:
        """GT of the frame: what the ego's and every live collaborator's scans hit, in range."""
        m, s, t = self.messages, self._sequence, self.frame_index
        counts = [m.hit_counts(s, t, EGO_INDEX, self.ego_domain)]
        counts += [m.hit_counts(s, t, self._agent_index(a, frame), c.domain) for a, c in self.churn.live.items()]
        return ground_truth(frame, counts, self.config.eval_range, self.config.min_gt_points)

    def _observe(self, frame: Frame) -> dict[str, Any]:
        """Every live agent's observation of frame ``frame`` (views of cached arrays: copy before handing out)."""
        obs: dict[str, Any] = {EGO: self._ego_observation()}
        for a in self.churn.live:
            obs[a] = self._collaborator_observation(a, frame)
        return obs

    def _ego_observation(self) -> dict[str, Any]:
        """The ego's boxes, the number of live collaborators and its action mask (all allowed)."""
        ego_msg = self.messages.ego_message(self._sequence, self.frame_index, self.ego_domain)
        o = {
            **pack_detections("detections", ego_msg.detections, self.config.max_boxes),
            "num_collaborators": len(self.churn.live),
            "action_mask": np.ones(EGO_MASK_SIZE, dtype=np.int8),  # flat: 3 alignment bits, 2 smoothing bits
        }
        if self.config.observe_ray_evidence:  # read-only views of the cache; step/reset return copies
            passes, hits = self.messages.ray_evidence(self._sequence, self.frame_index, self.ego_domain,
                                                      self.config.eval_range)
            o["ray_passes"], o["ray_hits"] = _read_only(passes), _read_only(hits)
        return o

    def _collaborator_observation(self, agent: str, frame: Frame) -> dict[str, Any]:
        """``agent``'s boxes, the ego's local decoding of its map, its reported pose and claimed architecture."""
        m, cfg = self.messages, self.config
        s, k = self._sequence, cfg.max_boxes
        now = self._routed(agent, frame, None)  # what it sends this frame (a replayer: an older frame)
        t, member, attack = self.frame_index if now.index is None else now.index, now.member, now.attack
        msg = m.message(s, t, *member, attack=attack)
        o = {
            **pack_detections("detections", msg.detections, k),
            **pack_detections("local_detections", m.local_decoding(s, t, *member, attack=attack), k),
            "pose": now.reported.astype(np.float32),
            "architecture": architecture_index(msg.info),
        }
        budget = None if self.links is None else self.links.config.receive_budget_bytes
        sizes = self._route_bytes(agent, frame) if cfg.observe_route_bytes or budget is not None else None
        o["action_mask"] = self._route_mask(sizes)
        if cfg.observe_route_bytes:
            o["route_bytes"] = sizes
        if cfg.observe_features:  # a read-only view of the cache here; what step/reset return is a copy
            o["features"] = _read_only(m.adapted(s, t, *member, attack=attack).cpu().numpy().astype(np.float32, copy=False))
        return o

    def _route_bytes(self, agent: str, frame: Frame) -> np.ndarray:
        """Bytes of ``agent``'s message of ``frame`` on each route (action index order), as the link
        would carry it: what a byte-aware router reads (``observation["route_bytes"]``)."""
        routes = [Route.DROP, Route.LATE, Route.INTERMEDIATE, *[Route.INTERMEDIATE] * len(self.route_codecs)]
        codecs = [None, None, None, *self.route_codecs]
        return np.array([self._message_bytes(agent, frame, r, c) for r, c in zip(routes, codecs)], dtype=np.float64)

    def _route_mask(self, sizes: np.ndarray | None) -> np.ndarray:
        """The allowed routes: all, unless a receive budget (``LinkConfig.receive_budget_bytes``) cannot
        carry a route's message (``sizes``; advisory, PettingZoo style: such a message is sent and not
        received)."""
        mask = np.ones(len(Route) + len(self.route_codecs), dtype=np.int8)
        budget = None if self.links is None else self.links.config.receive_budget_bytes
        if budget is not None and sizes is not None:
            mask[1:] = sizes[1:] <= budget
        return mask

    def _agent_info(self, agent: str, frame: Frame) -> dict[str, Any]:
        """``agent``'s info of frame ``frame``: the ego's frame and step, a collaborator's privileged truth."""
        if agent == EGO:
            return {"frame": (self._sequence, self.frame_index), "step": self._step,
                    "collaborators": len(self.churn.live)}
        c = self.churn.live[agent]
        i = self._agent_index(agent, frame)
        info = {"kind": c.kind, "model": c.model, "domain": c.domain, "entity": c.world_id,
                "entity_type": str(frame.agent_types[i]), "true_pose": self._relative_true(agent, frame),
                "true_world_pose": frame.agent_poses[i].copy(), "joined_step": c.joined_step}
        if self._has_attackers:  # only where some kind attacks: honest configs' infos stay as they were
            info["attack"] = None if c.attack is None else c.attack.kind  # type: ignore[attr-defined]
        self._last_privileged[agent] = info
        return {"truth": info}

    def _ego_step_info(self, r: StepResult) -> dict[str, Any]:
        """What a step adds to ``infos["ego"]``: AP table, routes, alignment, iterations (no wall-clock
        timings: seeded runs must give identical infos; they are on :attr:`last_timings`)."""
        return {"ap": r.score.ap, "reward_defined": r.score.defined, "num_gt": len(r.gt.boxes),
                "routes": {a: route.name for a, route in r.routes.items()}, "alignment": r.alignment.name,
                "smoothing": r.smoothing, "alignment_iterations": dict(r.iterations),
                "num_final": len(r.final), "failed_joins": self.churn.failed_joins,
                **({} if r.comm is None else {"comm": r.comm.frame.as_info()}),
                **({"codecs": dict(r.codecs)} if self.route_codecs else {})}

    @property
    def comm_totals(self) -> CommTotals | None:
        """The episode's bytes and messages so far under links (a copy), or None without links."""
        return None if self.links is None else replace(self.links.totals)

    # -- search -----------------------------------------------------------------------------
    def snapshot(self) -> Any:
        """An :class:`~hydra_env.env.snapshot.EnvSnapshot` of the episode's mutable state, for :meth:`restore`."""
        from hydra_env.env.snapshot import snapshot

        return snapshot(self)

    def restore(self, snap: Any) -> None:
        """Go back to ``snap``: stepping on gives, bit for bit, what stepping from then would have."""
        from hydra_env.env.snapshot import restore

        restore(self, snap)

    # -- rendering --------------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        """The BEV image of the current frame and last step (``rgb_array``), or shown (``human``)."""
        if self.render_mode is None:
            return None
        from hydra_env.env.render import render_step

        image = render_step(self)
        if self.render_mode == "human":
            from hydra_env.env.render import show

            self._viewer = show(image, self._viewer)
            return None
        return image

    def close(self) -> None:
        """Close the ``human`` viewer, if open."""
        if self._viewer is not None:
            from hydra_env.env.render import close

            close(self._viewer)
            self._viewer = None


def _check_arguments(config: Any, source: Any, render_mode: Any, seed: Any) -> None:
    """The constructor's arguments, checked before anything is built (``ValueError`` naming each)."""
    if config is not None and not isinstance(config, EnvConfig):
        hint = f"; for a preset pass preset={config!r} to hydra_env.parallel_env" if isinstance(config, str) else ""
        raise ValueError(f"config must be an EnvConfig or None; got {config!r} ({type(config).__name__}){hint}")
    if source is not None and not isinstance(source, FrameSource):
        raise ValueError(f"source must be a FrameSource (e.g. a SyntheticDataset or DiskDataset) or None; got "
                         f"{type(source).__name__}")
    modes = HydraParallelEnv.metadata["render_modes"]
    if render_mode is not None and (not isinstance(render_mode, str) or render_mode not in modes):
        raise ValueError(f"render_mode must be one of {modes} or None; got {render_mode!r}")
    problem = seed_error("HydraParallelEnv: seed", seed)
    if problem:
        raise ValueError(problem)


def _check_shared_messages(messages: MessageCache, config: EnvConfig, source: FrameSource) -> None:
    """``ValueError`` unless a message cache handed in (``messages=``, shared by envs that play the same
    frames: the bench's policies) computes exactly what this env's own would: the same source and
    :func:`~hydra_env.env.messages.message_cache_settings` (ego model, zoo, score threshold, aligners,
    message store, device)."""
    mine = {"source": source, **message_cache_settings(config)}
    theirs = {"source": messages.source, **messages.settings}
    for name, a in mine.items():
        b = theirs[name]
        if a is not b and a != b:
            raise ValueError(f"HydraParallelEnv: the shared message cache has {name} {b!r}, this env {a!r}")


def _check_source_sizes(config: EnvConfig, source: FrameSource) -> None:
    """``sequences`` and the episode length fit a frame source other than the config's dataset."""
    if config.sequences is not None:
        bad = [s for s in config.sequences if not 0 <= s < source.num_sequences]
        if bad:
            raise ValueError(f"EnvConfig.sequences {bad} out of range for a source of {source.num_sequences}")
    if config.frames_per_episode > source.num_frames:
        raise ValueError(f"EnvConfig: an episode of {config.frames_per_episode} frames (episode_length, else "
                         f"dataset.num_frames) exceeds the source's {source.num_frames} frames per sequence; set "
                         f"episode_length <= {source.num_frames} or dataset=source.config")


def _read_only(array: np.ndarray) -> np.ndarray:
    """``array`` itself, flagged not writeable (a view's flag: the memory it views is not touched)."""
    array.flags.writeable = False
    return array


def _read_only_copy(array: np.ndarray) -> np.ndarray:
    """A copy of ``array``, flagged not writeable."""
    return _read_only(np.array(array, copy=True))


def _read_only_detections(d: Detections) -> Detections:
    """A read-only copy (the original may be a message-cache entry)."""
    return Detections(_read_only_copy(d.boxes), _read_only_copy(d.scores), _read_only_copy(d.labels))


def _read_only_result(r: StepResult) -> StepResult:
    """``r`` with read-only copies of its arrays, as ``env.last`` exposes it: stage 1 may be a cache
    entry and the final boxes went into the accumulator, so a caller must not write them."""
    gt = GroundTruth(*(_read_only_copy(getattr(r.gt, f.name)) for f in fields(r.gt)))
    poses = {name: {a: _read_only_copy(p) for a, p in getattr(r, name).items()} for name in ("reported", "true", "used")}
    return replace(r, stage1=_read_only_detections(r.stage1), final=_read_only_detections(r.final), gt=gt,
                   routes=dict(r.routes), iterations=dict(r.iterations), timings_ms=dict(r.timings_ms), **poses)


def _discrete(agent: str, value: Any, n: int, what: str) -> int:
    """An integer action in ``[0, n)`` from an int, numpy integer or 0-d/size-1 integer array."""
    v = value
    if isinstance(v, np.ndarray) and v.size == 1 and np.issubdtype(v.dtype, np.integer):
        v = v.reshape(()).item()
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise ValueError(f"agent {agent!r}: action must be an integer {what}; got {value!r} "
                         f"({type(value).__name__})")
    if not 0 <= int(v) < n:
        raise ValueError(f"agent {agent!r}: action {int(v)} out of range [0, {n}) for {what}")
    return int(v)


def _has_bool(value: Any) -> bool:
    """Whether a list/tuple action holds a bool (numpy would turn ``[0, True]`` into ints)."""
    return isinstance(value, (list, tuple)) and any(isinstance(v, (bool, np.bool_)) for v in value)


def _ego_action(value: Any) -> tuple[Alignment, int]:
    """``[alignment, smoothing]`` from 2 integers (a list, tuple or integer array; no bools)."""
    try:
        arr = np.asarray(value)
    except Exception:  # noqa: BLE001
        arr = None
    if arr is None or arr.shape != (2,) or not np.issubdtype(arr.dtype, np.integer) or _has_bool(value):
        raise ValueError(f"agent 'ego': action must be 2 integers [alignment (0 NONE, 1 COALIGN, 2 AG_PGO), "
                         f"smoothing (0/1)]; got {value!r}")
    a, sm = int(arr[0]), int(arr[1])
    if not 0 <= a < len(Alignment):
        raise ValueError(f"agent 'ego': alignment {a} out of range [0, {len(Alignment)}) (0 NONE, 1 COALIGN, 2 AG_PGO)")
    if not 0 <= sm < SMOOTHING_CHOICES:
        raise ValueError(f"agent 'ego': smoothing {sm} must be 0 (off) or 1 (on)")
    return Alignment(a), sm

