"""``HydraParallelEnv``: heterogeneous collaborative perception as a PettingZoo ``ParallelEnv``.

Each episode plays frames of one dataset sequence from the ego vehicle's point of view. Agents
join (bound to a CAV or RSU in communication range, with a kind drawn from the config: backbone,
domain, seed, pose noise) and leave (lifetime over or out of range); ids are fresh per episode
(``"ego"``, ``"cav_000"``, ...). Every frame each collaborator sends its feature map, its boxes and
its noisy pose; observations hold its boxes, the ego's local decoding of its map (B_pred), its
reported pose and claimed architecture.

Actions apply to the frame last observed. A collaborator picks ``0 DROP, 1 LATE, 2 INTERMEDIATE``;
the ego picks ``[alignment, smoothing]``. The env then runs stage 1 (ego + INTERMEDIATE maps,
through ``adapt`` when shapes differ, warped with the reported poses, fused by the ego's fusion
net), stage 2 (LATE boxes projected with their poses, merged with stage 1's by rotated NMS or the
``stage2_merge`` operator of the config) and scores the final boxes with the frame's AP at
``reward_iou``, the same reward for every live agent (0.0 for agents that joined this step).
``infos["ego"]`` has the per-class AP table of the step at 0.3/0.5/0.7, the routes and timings;
``infos[a]["truth"]`` the privileged kind of each collaborator; ``env.accumulator`` the episode's
AP. Invalid actions raise ``ValueError`` (naming agent and value) before anything changes: an ego
action is two ints (a bool such as ``[0, True]`` is refused, not read as 1), a route one int.
``reset`` takes ``seed`` (None or an int >= 0) and ``options`` (None or a dict whose only key is
``"sequence"``, an int index); anything else raises ``ValueError`` before the env changes (the one
exception: PettingZoo's API test probes ``options={"options": 1}``, which is ignored), and
``step`` before the first ``reset`` raises ``RuntimeError`` saying so.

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

import time
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from types import MappingProxyType
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from hydra_env.checks import is_int, seed_error
from hydra_env.collab.alignment import AlignmentResult, ag_pgo, coalign
from hydra_env.collab.late import late_fusion
from hydra_env.collab.smoothing import PoseSmoother
from hydra_env.config import EnvConfig
from hydra_env.data.frame import FrameSource
from hydra_env.data.synthetic import SyntheticDataset
from hydra_env.env.churn import Churn
from hydra_env.env.perception import Perception
from hydra_env.env.reward import GroundTruth, StepScore, ground_truth, in_range, score_step
from hydra_env.env.spaces import (action_space_collaborator, action_space_ego, architecture_index, copy_tree,
                                  observation_space_collaborator, observation_space_ego, pack_detections)
from hydra_env.env.types import Alignment, Collaborator, Route
from hydra_env.geometry.transforms import se2_compose, se2_relative, wrap_angle
from hydra_env.metrics import DetectionAccumulator
from hydra_env.perception.types import Detections

__all__ = ["EGO", "RESET_OPTIONS", "HydraParallelEnv", "StepResult"]

EGO = "ego"
RESET_OPTIONS: tuple[str, ...] = ("sequence",)
"""Keys ``reset(options=...)`` accepts (``"sequence"``: the index of the sequence to play)."""
_SIGNATURE_PROBE = {"options": 1}
"""The one foreign ``options`` value tolerated (and ignored): PettingZoo's ``parallel_api_test``
calls ``reset(seed=0, options={"options": 1})`` to check that ``reset`` takes options."""
_CORRECTION_FLOOR = np.diag([1e-4, 1e-4, 1e-6])  # m^2, m^2, rad^2: a solved pose is never treated as exact
_SMOOTHER_STD_FLOOR = np.array([0.05, 0.05, np.deg2rad(0.05)])  # m, m, rad: floor of a report's std in the filter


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


class HydraParallelEnv(ParallelEnv):
    """The benchmark environment (see the module docstring). Build it with
    :func:`hydra_env.parallel_env`, or directly from an :class:`EnvConfig` (and optionally a frame
    source, e.g. a ``DiskDataset``, instead of the config's generated dataset)."""

    metadata = {"render_modes": ["rgb_array", "human"], "name": "hydra_v0", "is_parallelizable": True,
                "render_fps": 10}

    def __init__(self, config: EnvConfig | None = None, source: FrameSource | None = None,
                 render_mode: str | None = None, seed: int | None = None) -> None:
        _check_arguments(config, source, render_mode, seed)
        self.config = config if config is not None else EnvConfig()
        self.render_mode = render_mode
        self.source = source if source is not None else SyntheticDataset(self.config.dataset)
        if source is not None:
            _check_source_sizes(self.config, source)
        self.perception = Perception(self.source, self.config.ego_model, self.config.cache_entries,
                                     self.config.zoo_dir, self.config.score_threshold, self.config.cache_mb)
        ego = self.perception.ego_info
        self.ego_domain = ego.domain
        self._check_domains()  # also fails now on an unknown model
        pool = [f"cav_{i:03d}" for i in range(self.config.max_agents)]
        self.possible_agents = [EGO, *pool]
        self.agents: list[str] = []
        self.churn = Churn(self.config.churn, self.config.comm_range, pool, ego, self.perception.model_info)
        self.accumulator = DetectionAccumulator()
        k = self.config.max_boxes
        grid = ego.feature_grid
        feature_shape = (ego.feature_channels, grid.ny, grid.nx) if self.config.observe_features else None
        self._obs_spaces: dict[str, spaces.Space] = {EGO: observation_space_ego(k, self.config.max_agents)}
        self._act_spaces: dict[str, spaces.Space] = {EGO: action_space_ego()}
        for a in pool:
            self._obs_spaces[a] = observation_space_collaborator(k, feature_shape)
            self._act_spaces[a] = action_space_collaborator()
        self._rng = np.random.default_rng(seed)  # reset(seed=...) reseeds
        self._sequence = 0
        self._start = 0
        self._step = 0
        self._reported: dict[str, np.ndarray] = {}
        self._last_obs: dict[str, Any] = {}
        self._last_truth: dict[str, dict[str, Any]] = {}
        self._smoothers: dict[str, PoseSmoother] = {}
        self._smoothed_at: dict[str, float] = {}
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
                domain = spec.domain or self.perception.model_info(spec.model).domain
                if domain not in available:
                    how = "its AgentSpec.domain" if spec.domain else "its model's default domain"
                    needs.append((f"{where} {spec.model!r} ({how})", domain))
        if needs:
            listed = "; ".join(f"{who} runs on {domain!r}" for who, domain in needs)
            wanted = tuple(dict.fromkeys((*available, *(domain for _, domain in needs))))
            raise ValueError(f"EnvConfig: agents need domains the frame source does not scan (it scans {available}): "
                             f"{listed}. Add them to DatasetConfig.domains (e.g. domains={wanted}) or give each "
                             f"AgentSpec a domain the source scans")

    # -- spaces -----------------------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Space:
        try:
            return self._obs_spaces[agent]
        except KeyError:
            raise KeyError(f"unknown agent {agent!r}; possible agents are 'ego' and cav_000..") from None

    def action_space(self, agent: str) -> spaces.Space:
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
        return self._sequence

    @property
    def collaborators(self) -> Mapping[str, Collaborator]:
        """The live collaborators (privileged: their true kinds), as a read-only mapping."""
        return MappingProxyType(self.churn.live)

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
        sequence = self.check_reset(seed, options)  # raises before any change
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        cfg = self.config
        sequences = cfg.sequences if cfg.sequences is not None else range(self.source.num_sequences)
        if sequence is not None:
            self._sequence = sequence
        else:
            self._sequence = int(sequences[int(self._rng.integers(len(sequences)))])
        length = cfg.frames_per_episode
        self._start = int(self._rng.integers(0, self.source.num_frames - length + 1))
        self._step = 0
        self.accumulator.reset()
        self.churn.reset()
        self.last = None
        self._last_truth = {}
        self._smoothers, self._smoothed_at = {}, {}
        truth = self._truth()
        self.churn.initial(truth, self._rng)
        self.agents = [EGO, *self.churn.live]
        self._draw_reported_poses()
        obs = self._observe()
        self._last_obs = obs
        infos = {a: self._agent_info(a) for a in self.agents}
        self._was_reset = True
        return copy_tree(obs), copy_tree(infos)

    # -- step -------------------------------------------------------------------------------
    def step(self, actions: Mapping[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self._was_reset:
            raise RuntimeError("step() called before the first reset(); call reset() first")
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset()")
        routes, alignment, smoothing = self._parse_actions(actions)  # raises before any change
        t0 = time.perf_counter()
        result = self._fuse_and_score(routes, alignment, smoothing)
        result.timings_ms["step_total"] = (time.perf_counter() - t0) * 1e3
        self.last = _read_only_result(result)
        acting = list(self.agents)
        rewards = dict.fromkeys(acting, result.score.reward)
        terminations = dict.fromkeys(acting, False)
        truncations = dict.fromkeys(acting, False)
        ego_info = self._ego_step_info(result)
        if self._step + 1 >= self.config.frames_per_episode:  # the sequence ends: truncation for all
            truncations = dict.fromkeys(acting, True)
            obs = {a: self._last_obs[a] for a in acting}
            infos = {a: self._agent_info(a) for a in acting}
            infos[EGO].update(ego_info)
            self.agents = []
            return copy_tree(obs), rewards, terminations, truncations, copy_tree(infos)
        self._step += 1
        truth = self._truth()
        gone = self.churn.departures(truth, self._step)
        departed_obs = {a: self._last_obs[a] for a in gone}
        departed_info = {a: {"truth": self._last_truth.get(a, {}), "left": True} for a in gone}
        for a in gone:
            self._smoothers.pop(a, None)
            self._smoothed_at.pop(a, None)
        new = self.churn.arrivals(truth, self._step, self._rng)
        for a in gone:
            terminations[a] = True
        for c in new:
            rewards[c.agent_id] = 0.0
            terminations[c.agent_id] = False
            truncations[c.agent_id] = False
        self.agents = [EGO, *self.churn.live]
        self._draw_reported_poses()
        obs = self._observe()
        self._last_obs = obs
        infos = {a: self._agent_info(a) for a in self.agents}
        infos[EGO].update(ego_info)
        obs = {**obs, **departed_obs}
        infos.update(departed_info)
        return copy_tree(obs), rewards, terminations, truncations, copy_tree(infos)

    def _parse_actions(self, actions: Mapping[str, Any]) -> tuple[dict[str, Route], Alignment, bool]:
        """Validate the whole action dict; nothing changes before this returns."""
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
        routes = {a: Route(_discrete(a, actions[a], 3, "route (0 DROP, 1 LATE, 2 INTERMEDIATE)"))
                  for a in self.agents if a != EGO}
        alignment, smoothing = _ego_action(actions[EGO])
        return routes, alignment, bool(smoothing)

    def _fuse_and_score(self, routes: dict[str, Route], alignment: Alignment, smoothing: bool) -> StepResult:
        """Alignment, stage 1, AG-PGO, smoothing, stage 2 and the score of the current frame."""
        p, cfg = self.perception, self.config
        s, t = self._sequence, self.frame_index
        truth = self._truth()
        timings: dict[str, float] = {}
        iterations: dict[str, int] = {}
        inter = [a for a, r in routes.items() if r == Route.INTERMEDIATE]
        late = [a for a, r in routes.items() if r == Route.LATE]
        reported = {a: self._relative_reported(a) for a in routes}
        poses = dict(reported)
        corrections: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        if alignment == Alignment.COALIGN and inter + late:  # before stage 1: serves both branches
            t0 = time.perf_counter()
            members = inter + late
            ego_boxes = p.message(s, t, 0, p.ego_info.name, self.ego_domain).detections
            res = coalign(ego_boxes, [(self._message(a).detections, reported[a]) for a in members])
            corrections.update({a: (res.poses[i], res.covariance[i]) for i, a in enumerate(members) if res.corrected[i]})
            iterations["coalign"] = res.iterations
            timings["coalign"] = (time.perf_counter() - t0) * 1e3
        if alignment == Alignment.AG_PGO and inter and cfg.agpgo_intermediate:  # extension: before stage 1
            t0 = time.perf_counter()
            res = self._align_to(p.ego_alone(s, t, self.ego_domain), inter, reported)
            corrections.update({a: (res.poses[i], res.covariance[i]) for i, a in enumerate(inter) if res.corrected[i]})
            iterations["ag_pgo_intermediate"] = res.iterations
            timings["ag_pgo_intermediate"] = (time.perf_counter() - t0) * 1e3
        for a in inter:  # intermediate agents: CoAlign's (or AG-PGO's) correction, smoothed if asked
            poses[a] = self._pose_for(a, reported[a], corrections.get(a), smoothing)
        t0 = time.perf_counter()
        if inter:
            members = [(self._entity(a), self.churn.live[a].model, self.churn.live[a].domain) for a in inter]
            stage1 = p.stage1(s, t, self.ego_domain, members, np.array([poses[a] for a in inter]))
        else:
            stage1 = p.ego_alone(s, t, self.ego_domain)
        timings["stage1"] = (time.perf_counter() - t0) * 1e3
        if alignment == Alignment.AG_PGO and late:  # after stage 1: its boxes anchor the late agents
            t0 = time.perf_counter()
            res = self._align_to(stage1, late, reported)
            corrections.update({a: (res.poses[i], res.covariance[i]) for i, a in enumerate(late) if res.corrected[i]})
            iterations["ag_pgo"] = res.iterations
            timings["ag_pgo"] = (time.perf_counter() - t0) * 1e3
        for a in late:
            poses[a] = self._pose_for(a, reported[a], corrections.get(a), smoothing)
        for a, r in routes.items():  # dropped agents: keep their filters tracking
            if r == Route.DROP:
                self._pose_for(a, reported[a], None, smoothing)
        t0 = time.perf_counter()
        late_msgs = [(self._message(a).detections, poses[a]) for a in late]
        final = late_fusion(stage1, late_msgs, cfg.late_score_threshold, cfg.nms_iou, cfg.stage2_merge)
        final = final.select(in_range(final.boxes, cfg.eval_range))
        timings["stage2"] = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        gt = self._ground_truth()
        score = score_step(final, gt, cfg.reward_iou, self.accumulator)
        timings["score"] = (time.perf_counter() - t0) * 1e3
        true = {a: self._relative_true(a, truth) for a in routes}
        return StepResult(stage1, final, gt, score, routes, reported, true, poses, alignment, smoothing, iterations,
                          timings)

    def _align_to(self, anchors: Detections, agents: list[str], reported: dict[str, np.ndarray]) -> AlignmentResult:
        """AG-PGO of ``agents``' own boxes at their reported poses against fixed ego-frame ``anchors``
        (with each agent's nominal-accuracy prior when ``agpgo_prior``)."""
        prior_std = np.array([self._nominal_std(a) for a in agents]) if self.config.agpgo_prior else None
        return ag_pgo(anchors, [(self._message(a).detections, reported[a]) for a in agents], prior_std=prior_std)

    def _pose_for(self, agent: str, reported: np.ndarray, correction: tuple[np.ndarray, np.ndarray] | None,
                  smoothing: bool) -> np.ndarray:
        """Pose (ego frame) that places ``agent``'s message: the correction if any, else the reported
        pose; with ``smoothing`` the agent's Kalman filter output. Every live agent's filter steps
        once per frame (with the reported pose and the correction), whatever the flag, so that
        switching smoothing on finds a filter that has tracked the agent all along."""
        ego_pose = self._truth().agent_poses[0]
        reported_cov = np.diag(np.maximum(self._nominal_std(agent), _SMOOTHER_STD_FLOOR) ** 2)
        world_reported = se2_compose(ego_pose, reported)
        world_corr = None if correction is None else se2_compose(ego_pose, correction[0])
        corr_cov = None if correction is None else _rotate_cov(correction[1], ego_pose[2]) + _CORRECTION_FLOOR
        now = float(self._truth().timestamp)
        f = self._smoothers.get(agent)
        if f is None:
            f = self._smoothers[agent] = PoseSmoother(world_reported, reported_cov)
            smoothed = f.pose if world_corr is None else f.step(None, None, world_corr, corr_cov, dt=0.0)
        else:
            smoothed = f.step(world_reported, reported_cov, world_corr, corr_cov, dt=max(now - self._smoothed_at[agent], 0.0))
        self._smoothed_at[agent] = now
        if smoothing:
            return se2_relative(ego_pose, smoothed)
        return reported if correction is None else np.asarray(correction[0], dtype=np.float64)

    def _nominal_std(self, agent: str) -> np.ndarray:
        """``(x m, y m, yaw rad)`` std the agent's localisation claims for its reported pose: its
        ``PoseNoise`` (what the smoother's report covariance and AG-PGO's prior are built from)."""
        noise = self.churn.live[agent].noise_state.noise
        return np.array([noise.pos_std, noise.pos_std, np.deg2rad(noise.rot_std)])

    # -- observation ------------------------------------------------------------------------
    def _truth(self):  # noqa: ANN202
        return self.perception.truth(self._sequence, self.frame_index)

    def _entity(self, agent: str) -> int:
        return self._truth().agent_index(self.churn.live[agent].entity)

    def _message(self, agent: str):  # noqa: ANN202
        c = self.churn.live[agent]
        return self.perception.message(self._sequence, self.frame_index, self._entity(agent), c.model, c.domain)

    def _draw_reported_poses(self) -> None:
        truth = self._truth()
        self._reported = {}
        for a, c in self.churn.live.items():
            pose = truth.agent_poses[truth.agent_index(c.entity)] + c.noise_state.sample()
            pose[2] = wrap_angle(pose[2])
            self._reported[a] = pose

    def _relative_reported(self, agent: str) -> np.ndarray:
        return se2_relative(self._truth().agent_poses[0], self._reported[agent])

    def _relative_true(self, agent: str, truth) -> np.ndarray:  # noqa: ANN001
        return se2_relative(truth.agent_poses[0], truth.agent_poses[truth.agent_index(self.churn.live[agent].entity)])

    def _ground_truth(self) -> GroundTruth:
        p, s, t = self.perception, self._sequence, self.frame_index
        truth = self._truth()
        counts = [p.hit_counts(s, t, 0, self.ego_domain)]
        counts += [p.hit_counts(s, t, self._entity(a), c.domain) for a, c in self.churn.live.items()]
        return ground_truth(truth, counts, self.config.eval_range, self.config.min_gt_points)

    def _observe(self) -> dict[str, Any]:
        p, cfg = self.perception, self.config
        s, t, k = self._sequence, self.frame_index, cfg.max_boxes
        ego_msg = p.message(s, t, 0, p.ego_info.name, self.ego_domain)
        obs: dict[str, Any] = {EGO: {
            **pack_detections("detections", ego_msg.detections, k),
            "num_collaborators": len(self.churn.live),
            "action_mask": (np.ones(3, dtype=np.int8), np.ones(2, dtype=np.int8)),
        }}
        for a, c in self.churn.live.items():
            e = self._entity(a)
            msg = p.message(s, t, e, c.model, c.domain)
            o = {
                **pack_detections("detections", msg.detections, k),
                **pack_detections("local_detections", p.local_decoding(s, t, e, c.model, c.domain), k),
                "pose": self._relative_reported(a).astype(np.float32),
                "architecture": architecture_index(msg.info),
                "action_mask": np.ones(3, dtype=np.int8),
            }
            if cfg.observe_features:  # a read-only view of the cache here; what step/reset return is a copy
                o["features"] = _read_only(p.adapted(s, t, e, c.model, c.domain).numpy().astype(np.float32, copy=False))
            obs[a] = o
        return obs

    def _agent_info(self, agent: str) -> dict[str, Any]:
        s, t = self._sequence, self.frame_index
        if agent == EGO:
            return {"frame": (s, t), "step": self._step, "collaborators": len(self.churn.live)}
        c = self.churn.live[agent]
        truth = self._truth()
        e = truth.agent_index(c.entity)
        info = {"kind": c.kind, "model": c.model, "domain": c.domain, "entity": c.entity,
                "entity_type": str(truth.agent_types[e]), "true_pose": self._relative_true(agent, truth),
                "true_world_pose": truth.agent_poses[e].copy(), "joined_step": c.joined_step}
        self._last_truth[agent] = info
        return {"truth": info}

    def _ego_step_info(self, r: StepResult) -> dict[str, Any]:
        return {"ap": r.score.ap, "reward_defined": r.score.defined, "num_gt": len(r.gt.boxes),
                "routes": {a: route.name for a, route in r.routes.items()}, "alignment": r.alignment.name,
                "smoothing": r.smoothing, "alignment_iterations": dict(r.iterations),
                "timings_ms": dict(r.timings_ms), "num_final": len(r.final), "failed_joins": self.churn.failed_joins}

    # -- rendering --------------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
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
    return _read_only(np.array(array, copy=True))


def _read_only_detections(d: Detections) -> Detections:
    """A read-only copy (the original may be a perception-cache entry)."""
    return Detections(_read_only_copy(d.boxes), _read_only_copy(d.scores), _read_only_copy(d.labels))


def _read_only_result(r: StepResult) -> StepResult:
    """``r`` with read-only copies of its arrays, as ``env.last`` exposes it: stage 1 may be a cache
    entry and the final boxes went into the accumulator, so a caller must not write them."""
    gt = GroundTruth(*(_read_only_copy(getattr(r.gt, f.name)) for f in fields(r.gt)))
    poses = {name: {a: _read_only_copy(p) for a, p in getattr(r, name).items()} for name in ("reported", "true", "used")}
    return replace(r, stage1=_read_only_detections(r.stage1), final=_read_only_detections(r.final), gt=gt,
                   routes=dict(r.routes), iterations=dict(r.iterations), timings_ms=dict(r.timings_ms), **poses)


def _rotate_cov(cov: np.ndarray, yaw: float) -> np.ndarray:
    """An ego-frame pose covariance expressed in the world frame (rotate its x, y block by ``yaw``)."""
    c, s_ = np.cos(yaw), np.sin(yaw)
    r = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
    return r @ np.asarray(cov, dtype=np.float64) @ r.T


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
    if not 0 <= a < 3:
        raise ValueError(f"agent 'ego': alignment {a} out of range [0, 3) (0 NONE, 1 COALIGN, 2 AG_PGO)")
    if sm not in (0, 1):
        raise ValueError(f"agent 'ego': smoothing {sm} must be 0 (off) or 1 (on)")
    return Alignment(a), sm

