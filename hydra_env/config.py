"""Configuration of the environment: pose noise, agent kinds, churn, the env itself, paper presets.

Every dataclass is frozen and validated on construction, so a bad value fails where it is written
(with the field and value in the message), not deep inside a ``step``. Presets:

* ``latent``: E_P + H_P + X_P (pp-d1-s1) + X_P (pp-d0-s7), three collaborators for the whole episode;
* ``arch``: E_P + H_P + X_S (second-d0-s3) + X_V (voxelnet-d0-s4), likewise;
* ``churn``: collaborators of random kinds arrive (Poisson) and leave (exponential lifetimes, or
  when they drive out of communication range);
* ``attack``: ``latent``'s three collaborators, the H_P one an attacker (:func:`attack_churn`; a
  spoofer unless ``make_config(..., attack=...)`` names another), joining in a drawn order.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from typing import Any, Literal

from hydra_env.comm.codecs import codec_from_spec
from hydra_env.comm.link import GilbertElliott, LinkConfig
from hydra_env.core.checks import check_field, is_finite_real, is_int, is_real, show
from hydra_env.core.classes import CLASS_NAMES
from hydra_env.core.names import MERGE_OPERATORS, is_device_name, is_model_name
from hydra_env.core.plugins import check_allow_modules, is_plugin_model, is_plugin_target
from hydra_env.data.synthetic import DatasetConfig

__all__ = ["ATTACKER_MODEL", "ATTACK_KINDS", "AgentSpec", "Attack", "ChurnConfig", "attack_churn", "with_attackers", "EnvConfig", "GilbertElliott", "LinkConfig", "MAX_AGENTS", "MAX_ARRIVAL_RATE", "MAX_BOXES", "MAX_POS_STD",
           "MAX_ROT_STD", "PRESETS", "PoseNoise", "make_config"]

MAX_POS_STD = 100.0
"""Largest ``PoseNoise.pos_std`` (metres): beyond the default 70 m comm range a reported position
carries no information, and far larger values overflow the pose arithmetic."""

MAX_ROT_STD = 180.0
"""Largest ``PoseNoise.rot_std`` (degrees): a yaw std of half a turn is already uniform heading."""

MAX_ARRIVAL_RATE = 100.0
"""Largest ``ChurnConfig.arrival_rate`` (expected arrivals per step; each arrival is a draw and a
join attempt, so ``1e9`` would hang a step)."""

MAX_AGENTS = 1024
"""Largest ``EnvConfig.max_agents`` (one observation and action space is built per pool id)."""

MAX_BOXES = 10_000
"""Largest ``EnvConfig.max_boxes`` (every observation pads two ``(max_boxes, 8)`` arrays per agent)."""


def _finite_nonneg(cls: str, name: str, value: Any, top: float = math.inf) -> None:
    """``value`` is a real number (not a bool or str) in ``[0, top]``."""
    ok = is_finite_real(value) and 0 <= value <= top
    check_field(ok, cls, name, value, "a finite number >= 0" if math.isinf(top) else f"a number in [0, {top:g}]")


def _bool(cls: str, name: str, value: Any) -> None:
    """``value`` is a bool (``1`` is not ``True``: a flag set by mistake from a count is reported)."""
    check_field(isinstance(value, bool), cls, name, value, "a bool (True or False)")


@dataclass(frozen=True)
class PoseNoise:
    """Noise on the poses non-ego agents report (CoAlign/HEAL convention): an offset of x, y (metres)
    and yaw (*degrees*) added to each agent's true pose; all zero (the default) is exact poses."""

    pos_std: float = 0.0
    """Std of the x and y offsets, metres: x, y ~ N(0, pos_std); in [0, ``MAX_POS_STD`` = 100]."""
    rot_std: float = 0.0
    """Std of the yaw offset, *degrees*: yaw ~ N(0, rot_std); in [0, ``MAX_ROT_STD`` = 180]."""
    distribution: Literal["gaussian", "laplace"] = "gaussian"
    """``"gaussian"`` (default) or ``"laplace"`` (Laplace with scale = std)."""
    model: Literal["iid", "bias", "ar1"] = "iid"
    """How the offsets evolve: ``"iid"`` (default) a fresh draw every frame, ``"bias"`` one draw per
    agent for its whole stay (what OpenCOOD's reseeding produces), ``"ar1"`` temporally correlated
    ``e_t = rho e_{t-1} + sqrt(1 - rho^2) eps_t`` (same marginal std)."""
    rho: float = 0.9
    """Frame-to-frame correlation of the ``"ar1"`` model, in [0, 1) (read by no other model)."""

    def __post_init__(self) -> None:
        _finite_nonneg("PoseNoise", "pos_std", self.pos_std, MAX_POS_STD)
        _finite_nonneg("PoseNoise", "rot_std", self.rot_std, MAX_ROT_STD)
        check_field(isinstance(self.distribution, str) and self.distribution in ("gaussian", "laplace"), "PoseNoise",
                    "distribution", self.distribution, "'gaussian' or 'laplace'")
        check_field(isinstance(self.model, str) and self.model in ("iid", "bias", "ar1"), "PoseNoise", "model",
                    self.model, "'iid', 'bias' or 'ar1'")
        check_field(is_real(self.rho) and 0.0 <= self.rho < 1.0, "PoseNoise", "rho", self.rho, "a number in [0, 1)")

    @classmethod
    def sigma(cls, s: float, **kwargs: Any) -> PoseNoise:
        """The paper's ``sigma``: pos_std = s metres and rot_std = s degrees."""
        return cls(pos_std=s, rot_std=s, **kwargs)

    @property
    def is_zero(self) -> bool:
        return self.pos_std == 0.0 and self.rot_std == 0.0


ATTACK_KINDS: tuple[str, ...] = ("spoof", "remove", "perturb", "pose", "replay")
"""The attacks an :class:`Attack` models (issue 31; ``docs/attacks.md``)."""


def _interval(cls: str, name: str, value: Any, low: float, high: float) -> None:
    """``value`` is a pair ``(a, b)`` of finite numbers with ``low <= a <= b <= high``."""
    ok = (isinstance(value, tuple) and len(value) == 2 and all(is_finite_real(v) for v in value)
          and low <= value[0] <= value[1] <= high)
    check_field(ok, cls, name, value, f"a pair (a, b) of numbers with {low:g} <= a <= b <= {high:g}")


@dataclass(frozen=True)
class Attack:
    """How a collaborator lies: one documented model of a published attack, deterministic under the
    env's seed. Which agents attack is privileged: only ``infos[agent]["truth"]["attack"]`` says it.

    * ``"spoof"``: a ghost vehicle ``ghost_distance`` metres ahead of the ego (drawn once per stay) in
      its boxes and, with ``feature_attack``, in its map (a targeted PGD on the ego's head: the ego's
      decoding of the map shows it; Zhang et al., USENIX Security 2024, spoofing at late and
      intermediate fusion);
    * ``"remove"``: its boxes within ``remove_radius`` of the ego taken out and, with
      ``feature_attack``, suppressed in its map (targeted PGD; their object removal);
    * ``"perturb"``: ROBOSAC's untargeted PGD (ICCV 2023) on its map, raising the ego head's loss on
      the fused output of the ego and this agent against their clean detections; its boxes honest;
    * ``"pose"``: reports its pose off by ``pose_offset`` (metres, metres, degrees; the same offset
      every frame, on top of its pose noise);
    * ``"replay"``: sends the message of ``lag`` frames before (at most back to the frame it joined)
      as the current one: map, boxes and the pose it had then.

    The PGD runs ``iterations`` signed-gradient steps of ``step_size`` inside an L-inf ball of
    ``eps`` (feature units; ROBOSAC: 0.5, 15 steps of 0.1). The default 5 steps keep an attacked
    step under 1 s on 2 cores (0.63 s a cold step with one spoofer against 0.25 s attack-free,
    ``docs/attacks.md``); each frame's attack is computed once per frame and agent and cached like
    the honest message.
    """

    kind: str
    """One of :data:`ATTACK_KINDS`."""
    ghost_distance: tuple[float, float] = (5.0, 30.0)
    """``spoof``: range (metres, ego frame, ahead) the ghost's distance is drawn from, uniformly."""
    remove_radius: float = 30.0
    """``remove``: boxes whose centre lies within this many metres of the ego are removed."""
    feature_attack: bool = True
    """``spoof`` / ``remove``: also attack the map (PGD), not only the boxes."""
    eps: float = 0.5
    """PGD: L-inf bound of the map perturbation (feature units), in (0, 100]."""
    iterations: int = 5
    """PGD: signed-gradient steps, in [1, 100]."""
    step_size: float = 0.1
    """PGD: size of each step (feature units), in (0, 100]."""
    pose_offset: tuple[float, float, float] = (2.0, 2.0, 5.0)
    """``pose``: (x m, y m, yaw degrees) added to the reported world pose."""
    lag: int = 10
    """``replay``: how many frames old the replayed message is, in [1, 1000]."""

    def __post_init__(self) -> None:
        check_field(isinstance(self.kind, str) and self.kind in ATTACK_KINDS, "Attack", "kind", self.kind,
                    f"one of {list(ATTACK_KINDS)}")
        _interval("Attack", "ghost_distance", self.ghost_distance, 0.0, 200.0)
        check_field(is_finite_real(self.remove_radius) and 0 < self.remove_radius <= 200, "Attack", "remove_radius",
                    self.remove_radius, "a number in (0, 200]")
        _bool("Attack", "feature_attack", self.feature_attack)
        for name in ("eps", "step_size"):
            value = getattr(self, name)
            check_field(is_finite_real(value) and 0 < value <= 100, "Attack", name, value, "a number in (0, 100]")
        check_field(is_int(self.iterations) and 1 <= self.iterations <= 100, "Attack", "iterations", self.iterations,
                    "an int in [1, 100]")
        off = self.pose_offset
        check_field(isinstance(off, tuple) and len(off) == 3 and all(is_finite_real(v) for v in off)
                    and max(abs(off[0]), abs(off[1])) <= MAX_POS_STD and abs(off[2]) <= 180, "Attack", "pose_offset",
                    off, f"(x m, y m, yaw deg) with |x|, |y| <= {MAX_POS_STD:g} and |yaw| <= 180")
        check_field(is_int(self.lag) and 1 <= self.lag <= 1000, "Attack", "lag", self.lag, "an int in [1, 1000]")

    @property
    def attacks_map(self) -> bool:
        """Whether the agent's map is changed (a PGD runs): perturb, and spoof / remove with ``feature_attack``."""
        return self.kind == "perturb" or (self.kind in ("spoof", "remove") and self.feature_attack)


@dataclass(frozen=True)
class AgentSpec:
    """One kind of collaborator: its detector (a zoo name or a plug-in), sensor domain, pose noise, mix weight."""

    model: str
    """The agent's detector: a zoo model name (e.g. ``"pp-d1-s1"``; no path separators, no ``..``), or
    ``"plugin:NAME"``, a detector plug-in (``docs/plugins.md``: NAME an entry point of group
    ``hydra_env.detectors``, or ``module:factory`` of a module in ``EnvConfig.allow_modules``), loaded
    and checked when the env is built."""
    domain: str | None = None
    """Sensor domain of the agent's scans (a registered domain the dataset scans); ``None`` (default):
    the model's training domain."""
    pose_noise: PoseNoise | None = None
    """Noise on the poses this agent reports; ``None`` (default): the config's default,
    :attr:`ChurnConfig.pose_noise`."""
    weight: float = 1.0
    """Relative probability of this kind in :attr:`ChurnConfig.mix` (a finite number > 0)."""
    link: LinkConfig | None = None
    """This kind's link to the ego (e.g. an RSU's fibre-backed one), overriding ``EnvConfig.link``,
    which must then be set (the ego's receive budget is its); ``None`` (default): ``EnvConfig.link``."""
    attack: Attack | None = None
    """How agents of this kind lie (:class:`Attack`); ``None`` (default): honest."""

    def __post_init__(self) -> None:
        check_field(is_model_name(self.model) or is_plugin_model(self.model), "AgentSpec", "model", self.model,
                    "a zoo model name (letters, digits, '.', '_', '-'; no path separators or '..') or 'plugin:NAME'")
        if self.domain is not None:
            from hydra_env.world.domains import DOMAINS

            check_field(isinstance(self.domain, str) and self.domain in DOMAINS, "AgentSpec", "domain", self.domain,
                        f"one of {sorted(DOMAINS)}")
        check_field(self.pose_noise is None or isinstance(self.pose_noise, PoseNoise), "AgentSpec", "pose_noise",
                    self.pose_noise, "a PoseNoise or None")
        check_field(is_finite_real(self.weight) and self.weight > 0, "AgentSpec", "weight", self.weight,
                    "a finite number > 0")
        check_field(self.link is None or isinstance(self.link, LinkConfig), "AgentSpec", "link", self.link,
                    "a LinkConfig or None")
        check_field(self.attack is None or isinstance(self.attack, Attack), "AgentSpec", "attack", self.attack,
                    "an Attack or None")


@dataclass(frozen=True)
class ChurnConfig:
    """Who collaborates, when: agents present at reset, Poisson arrivals, lifetimes, departures."""

    initial: tuple[AgentSpec, ...] = ()
    """Agents that join at reset, in order (while world entities in comm range are free)."""
    mix: tuple[AgentSpec, ...] = ()
    """Kinds of arriving agents: each arrival's kind is drawn from them by :attr:`AgentSpec.weight`;
    non-empty when ``arrival_rate > 0``."""
    arrival_rate: float = 0.0
    """Expected number of arrivals per step (Poisson); 0 (default) is none; at most
    ``MAX_ARRIVAL_RATE`` (100 per step)."""
    mean_lifetime: float | None = None
    """Mean length of a stay, steps (exponential lifetimes; a finite number > 0); ``None`` (default)
    keeps an agent until the episode ends."""
    leave_out_of_range: bool = True
    """Whether a stay also ends when the agent's entity drives out of comm range (default ``True``)."""
    pose_noise: PoseNoise = field(default_factory=PoseNoise)
    """Pose noise of the specs that do not set their own (default: none)."""
    shuffle_initial: bool = False
    """Whether the agents of :attr:`initial` join in an order drawn at each reset (default ``False``: in
    order), so that which agent id a kind gets varies by episode (the ``attack`` preset: a router
    cannot learn that ``cav_000`` lies)."""

    def __post_init__(self) -> None:
        for name in ("initial", "mix"):
            value = getattr(self, name)
            check_field(isinstance(value, tuple) and all(isinstance(a, AgentSpec) for a in value), "ChurnConfig", name,
                        value, "a tuple of AgentSpec")
        _finite_nonneg("ChurnConfig", "arrival_rate", self.arrival_rate, MAX_ARRIVAL_RATE)
        check_field(self.arrival_rate == 0 or bool(self.mix), "ChurnConfig", "mix", self.mix,
                    "non-empty when arrival_rate > 0")
        if self.mean_lifetime is not None:
            check_field(is_finite_real(self.mean_lifetime) and self.mean_lifetime > 0, "ChurnConfig", "mean_lifetime",
                        self.mean_lifetime, "a finite number > 0 or None")
        _bool("ChurnConfig", "leave_out_of_range", self.leave_out_of_range)
        check_field(isinstance(self.pose_noise, PoseNoise), "ChurnConfig", "pose_noise", self.pose_noise, "a PoseNoise")
        _bool("ChurnConfig", "shuffle_initial", self.shuffle_initial)

    def noise_of(self, spec: AgentSpec) -> PoseNoise:
        """The pose noise of agents of ``spec``: its own, else this config's default."""
        return spec.pose_noise if spec.pose_noise is not None else self.pose_noise


def _is_codec_spec(spec: Any) -> bool:
    """Whether ``spec`` names a route codec (:func:`hydra_env.comm.codecs.codec_from_spec`)."""
    try:
        codec_from_spec(spec)
    except ValueError:
        return False
    return True


def _default_dataset() -> DatasetConfig:
    return DatasetConfig(seed=0, num_sequences=8, num_frames=50, domains=("d0", "d1", "d2"))


@dataclass(frozen=True)
class EnvConfig:
    """The environment: data, ranges, reward, observation options and churn. Frozen and validated
    strictly on construction: counts are ints and flags bools (``True`` is not ``1``), magnitudes real
    numbers (a string is refused, not parsed), and every invalid value raises ``ValueError`` naming
    the field and the value. What needs the model zoo (each model's default domain among the frame
    source's domains, each of ``feature_aligners`` trained for ``ego_model``) is checked when the env
    is built, as are ``sequences`` and the episode length against a ``FrameSource`` passed instead
    of ``dataset``.
    """

    dataset: DatasetConfig = field(default_factory=_default_dataset)
    """Generates the frames (or pass a ``FrameSource`` to the env); default: seed 0, 8 sequences of
    50 frames in domains d0, d1 and d2. Its domains must include every ``AgentSpec.domain`` set."""
    churn: ChurnConfig = field(default_factory=ChurnConfig)
    """Who collaborates, when (see :class:`ChurnConfig`; the presets of :func:`make_config` set it);
    default: nobody."""
    ego_model: str = "pp-d0-s0"
    """Zoo name of the ego's model, whose collaborative path (fusion net + fused head) runs stage 1;
    default PointPillars of domain d0, seed 0."""
    episode_length: int | None = None
    """Frames (steps) an episode plays, an int in [1, ``dataset.num_frames``]; ``None`` (default): a
    whole sequence (:attr:`frames_per_episode`)."""
    sequences: tuple[int, ...] | None = None
    """Indices of the sequences an episode is drawn from (one per episode), a non-empty tuple in
    [0, ``dataset.num_sequences``); ``None`` (default): all."""
    eval_range: float = 48.0
    """Ground truth and final detections are kept inside it: metres, half side of a square around
    the ego (a finite number > 0)."""
    comm_range: float = 70.0
    """Agents join within it (and, with :attr:`ChurnConfig.leave_out_of_range`, leave beyond it):
    metres from the ego (a finite number > 0)."""
    reward_iou: float = 0.5
    """IoU of the per-step AP reward (default: AP@0.5), in (0, 1)."""
    min_gt_points: int = 1
    """An object is ground truth when at least this many points of the ego's or a connected agent's
    scan hit it (an int >= 1; see :mod:`hydra_env.env.reward`)."""
    score_threshold: float = 0.1
    """Score below which every detector decoding of the env (an agent's own boxes, a local decoding,
    the fused head) drops a box, in [0, 1)."""
    late_score_threshold: float = 0.2
    """Score below which LATE agents' boxes (and the own boxes stage 1 merges, see
    ``stage1_box_classes``) are dropped before merging, in [0, 1); default 0.20, OpenCOOD's
    late-fusion default."""
    nms_iou: float = 0.15
    """IoU at which boxes are merged, by stage 2 (``stage2_merge``) and by stage 1's own-box merge
    (``stage1_box_merge``), in (0, 1); default 0.15, OpenCOOD's late-fusion default (class-agnostic
    rotated NMS at 0.15)."""
    stage2_merge: str = "nms"
    """How stage 2 merges stage-1 boxes with LATE boxes (at ``nms_iou``), one of ``MERGE_OPERATORS``:
    ``"nms"`` (default, the paper's and OpenCOOD's operator), ``"anchor"`` (stage-1 boxes suppress
    overlapping late boxes whatever the scores), ``"calibrated"`` (each late source's scores
    quantile-matched to stage 1's, then NMS) or ``"wbf"`` (weighted box fusion); the last three are
    extensions beyond the paper. See :mod:`hydra_env.collab.merge`."""
    max_agents: int = 16
    """Size of the pool of fresh collaborator ids of one episode (ids are never reused), an int in
    [len(churn.initial), ``MAX_AGENTS`` = 1024]."""
    max_boxes: int = 100
    """Rows of the padded box arrays of observations, an int in [1, ``MAX_BOXES`` = 10000]."""
    observe_features: bool = False
    """Whether observations add each message's feature map (adapted to the ego's grid); default off."""
    cache_entries: int = 4096
    """Most entries of the message cache, an int >= 0 (0 caches nothing); with ``cache_mb`` it bounds
    that cache (about 20 MB per frame of the ``latent`` preset, mostly feature maps)."""
    cache_mb: float = 1024.0
    """Most megabytes (MiB) the message cache holds beyond its newest entry, a finite number >= 0
    (the other bound, with ``cache_entries``)."""
    device: str = "cpu"
    """Where the models run: ``"cpu"`` (default), ``"cuda"`` or ``"cuda:N"``. Checked when the env is
    built: a CUDA device torch cannot use is refused with what torch reports, and so are models that
    run on the CPU only (SECOND, VoxelNet); nothing falls back to the CPU unnoticed."""
    message_store: str | None = None
    """A message store (a folder built by ``hydra-env cache build``): the action-independent
    products of each frame (detector messages, local decodings, hit counts) are read from it by memory
    map, and computed as without it where it holds none; ``None`` (default): computed. Same values
    either way (tested)."""
    zoo_dir: str | None = None
    """Overrides the model zoo folder (a path, str or PathLike); ``None`` (default): ``$HYDRA_ENV_ZOO``
    if set, else the shipped zoo."""
    agpgo_prior: bool = True
    """An extension beyond the paper (default on): AG-PGO gets a prior on each LATE agent's reported
    pose with the agent's nominal accuracy (its ``PoseNoise`` std, floored), so that weak or biased
    anchors cannot move an exact pose. ``False`` runs the paper's AG-PGO (exactly so with
    ``agpgo_intermediate=False`` too)."""
    agpgo_intermediate: bool = True
    """An extension beyond the paper, which corrects LATE agents only (default on): the AG_PGO action
    also corrects each INTERMEDIATE agent's pose before stage 1, with its own boxes against the
    ego's (same prior as ``agpgo_prior``), so that a noisy pose does not misplace its map. ``False``
    is the paper's setting."""
    stage1_box_classes: tuple[str, ...] = ("pedestrian",)
    """An extension beyond the paper (default ``("pedestrian",)``): the classes (distinct names of
    ``CLASS_NAMES``) for which stage 1 also merges the ego's and the INTERMEDIATE agents' own boxes
    (every agent sends them with its features) with the fused head's, by ``stage1_box_merge``: the
    fused head ranks one-cell objects badly where each agent's own head scores them well
    (``docs/benchmarks.md``). ``()`` is pure feature fusion, the paper's stage 1."""
    stage1_box_merge: str = "wbf"
    """An extension beyond the paper (used only with ``stage1_box_classes``, whose ``()`` is the
    paper's stage 1): how stage 1 merges those own boxes with the fused head's, one of the stage-2
    operators (``MERGE_OPERATORS``); default ``"wbf"``."""
    feature_aligners: tuple[str, ...] = ()
    """An extension beyond the paper's env (it runs the HEAL baselines): names (distinct) of trained
    aligners of the zoo (``<zoo>/aligners``, :mod:`hydra_env.perception.aligner_zoo`; e.g. HEAL's
    ``heal-second-d0-s3``). A message from an aligner's sender model reaches stage 1 and the local
    decoding through it instead of the naive ``adapt``; each must be trained for ``ego_model``, at
    most one per sender model (checked when the env is built). ``()`` (default): every message
    through ``adapt``, the paper's setting."""
    feature_codecs: tuple[str, ...] = ()
    """Extra routes (distinct codec specs, :func:`hydra_env.comm.codecs.codec_from_spec`: ``"fp16"``,
    ``"int8"``, ``"sparse"``, ``"sparse@T"``, ``"learned@R"`` (the shipped 1x1 compressor, R 4 or 8) or
    ``"codebook@256"`` (CodeFilling's codebook)): action ``3 + i`` sends the INTERMEDIATE map through
    ``feature_codecs[i]`` (fused as the ego decodes it, sized as encoded). ``()`` (default): the
    three routes DROP, LATE, INTERMEDIATE (dense float32) of today."""
    link: LinkConfig | None = None
    """Links that cost (a :class:`~hydra_env.comm.link.LinkConfig`: bandwidth, delay, loss, a receive
    budget): every message gets a size, a delay and a fate, reported in ``infos[a]["comm"]``. ``None``
    (default): free, instant links, today's env exactly (no ``"comm"`` infos)."""
    observe_ray_evidence: bool = False
    """Whether the ego's observation adds ``ray_passes`` and ``ray_hits``: per 0.5 m BEV cell of its
    ``eval_range`` square, the samples of its own LiDAR rays that crossed the cell at body height and
    the points it hit there (:func:`hydra_env.collab.occupancy.ray_evidence`), what an
    occupancy-consistency defense checks claimed boxes against. Default off: today's observations."""
    occupancy_filter: float | None = None
    """A defense beyond the paper (issue 31): after stage 2, drop every final box that none of the ego's
    own points hit although its rays crossed the box's footprint at body height at least this many
    samples per 0.5 m cell (:func:`hydra_env.collab.occupancy.free_space_conflicts`; the bench's
    ``occupancy_filter`` plays :data:`hydra_env.collab.occupancy.BOX_FILTER_DENSITY`, ``docs/attacks.md``):
    a box the ego saw through cannot be there. ``None`` (default): off, today's fusion."""
    pose_check: float | None = None
    """A defense beyond the paper (issue 31): before stage 1, the paper's AG-PGO without the prior
    (the claimed accuracy is not trusted; :data:`hydra_env.env.suspicion.POSE_CHECK`'s wide first gate)
    fits every routed collaborator's own boxes to the ego's; one it moves by more than this many
    metres, or by more than twice this many degrees, to a pose where more of its boxes pair with the
    ego's than at its report (:func:`hydra_env.env.suspicion.repose`), is fused at the pose its boxes
    say instead of the one it reports, with :data:`hydra_env.env.pipeline.REPOSED_STD` as its accuracy (a pose liar
    keeps its map's gain; 1.5 separates the issue-31 liar from honest agents on held-out worlds,
    ``docs/attacks.md``). ``None`` (default): off, today's fusion."""
    observe_route_bytes: bool = False
    """Whether each collaborator's observation adds ``route_bytes``, its message's size on each route
    (bytes, float64, action order), what a byte-aware router reads; needs ``link``. Default off, so
    that an ideal link leaves today's observations exactly as they are."""
    comm_cost: float = 0.0
    """Lambda, the reward's price per Mbit (10^6 bits) the ego receives: reward = AP - lambda x Mbit,
    a finite number >= 0; above 0 it needs ``link`` (only a link counts bytes). Default 0."""
    fusion_operator: str | None = None
    """The ego's stage-1 fusion as a plug-in (issue 33, ``docs/plugins.md``): the name of an entry point
    of group ``hydra_env.fusion``, or ``module:factory`` of a module in :attr:`allow_modules`. It fuses
    the ego's map with the INTERMEDIATE members' maps (adapted to the ego's grid) into stage-1 boxes,
    and is checked against ``ego_model``'s card when the env is built; local decodings (the domain
    classifier's B_pred) stay the ego model's. ``None`` (default): the ego model's own fusion net."""
    allow_modules: tuple[str, ...] = ()
    """Modules whose ``module:factory`` plug-ins (``fusion_operator``, ``AgentSpec.model`` of
    ``"plugin:module:factory"``) may be imported (``--allow-module``); an installed entry point needs
    none. Default ``()``: entry points only (``docs/trust.md``)."""

    def __post_init__(self) -> None:
        self._check_parts()
        self._check_episode()
        self._check_numbers()
        self._check_sizes()
        self._check_flags()
        self._check_occupancy_filter()
        self._check_agents()

    def _check_parts(self) -> None:
        """Nested configs and names (types first: later checks read their fields)."""
        c = "EnvConfig"
        check_field(isinstance(self.dataset, DatasetConfig), c, "dataset", self.dataset, "a DatasetConfig")
        check_field(isinstance(self.churn, ChurnConfig), c, "churn", self.churn, "a ChurnConfig")
        check_field(is_model_name(self.ego_model), c,
                    "ego_model", self.ego_model, "a zoo model name")
        check_field(is_device_name(self.device), c, "device", self.device, "'cpu', 'cuda' or 'cuda:N'")
        check_field(self.fusion_operator is None or is_plugin_target(self.fusion_operator), c, "fusion_operator",
                    self.fusion_operator, "None, an entry point name of group 'hydra_env.fusion' or module:factory")
        check_field(isinstance(self.allow_modules, tuple), c, "allow_modules", self.allow_modules,
                    "a tuple of dotted module names")
        try:
            check_allow_modules(self.allow_modules)
        except ValueError as exc:
            raise ValueError(f"EnvConfig.allow_modules: {exc}") from None
        check_field(self.message_store is None or (isinstance(self.message_store, (str, os.PathLike))
                                                   and str(self.message_store) != ""), c, "message_store",
                    self.message_store, "a folder path (str or PathLike) or None")
        check_field(self.zoo_dir is None or isinstance(self.zoo_dir, (str, os.PathLike)), c, "zoo_dir", self.zoo_dir,
                    "a folder path (str or PathLike) or None")
        for name in ("stage2_merge", "stage1_box_merge"):
            v = getattr(self, name)
            check_field(isinstance(v, str) and v in MERGE_OPERATORS, c, name, v, f"one of {list(MERGE_OPERATORS)}")
        classes = self.stage1_box_classes
        ok = (isinstance(classes, tuple) and all(isinstance(n, str) and n in CLASS_NAMES for n in classes)
              and len(set(classes)) == len(classes))
        check_field(ok, c, "stage1_box_classes", classes, f"a tuple of distinct class names from {list(CLASS_NAMES)}")
        aligners = self.feature_aligners
        ok = (isinstance(aligners, tuple) and len(set(aligners)) == len(aligners)
              and all(is_model_name(n) for n in aligners))
        check_field(ok, c, "feature_aligners", aligners, "a tuple of distinct aligner names of the zoo")
        codecs = self.feature_codecs
        ok = isinstance(codecs, tuple) and len(set(codecs)) == len(codecs) and all(_is_codec_spec(s) for s in codecs)
        check_field(ok, c, "feature_codecs", codecs,
                    "a tuple of distinct codec specs ('fp16', 'int8', 'sparse', 'sparse@T' with T in [0, 1), "
                    "'learned@R' with R 4 or 8, 'codebook@256')")

    def _check_episode(self) -> None:
        """Episode length and sequence choice against the dataset's sizes."""
        c, ds = "EnvConfig", self.dataset
        if self.episode_length is not None:
            check_field(is_int(self.episode_length) and 1 <= self.episode_length <= ds.num_frames, c, "episode_length",
                        self.episode_length, f"an int in [1, {ds.num_frames}] or None")
        if self.sequences is not None:
            ok = (isinstance(self.sequences, tuple) and len(self.sequences) > 0
                  and all(is_int(s) and 0 <= s < ds.num_sequences for s in self.sequences))
            check_field(ok, c, "sequences", self.sequences,
                        f"a non-empty tuple of sequence indices in [0, {ds.num_sequences}) or None")

    def _check_numbers(self) -> None:
        """Ranges, IoUs, thresholds and the cache's megabytes: real numbers (no bools, no strings)."""
        c = "EnvConfig"
        for name in ("eval_range", "comm_range"):
            v = getattr(self, name)
            check_field(is_finite_real(v) and v > 0, c, name, v, "a finite number > 0")
        for name in ("reward_iou", "nms_iou"):
            v = getattr(self, name)
            check_field(is_real(v) and 0 < v < 1, c, name, v, "a number in (0, 1)")
        for name in ("score_threshold", "late_score_threshold"):
            v = getattr(self, name)
            check_field(is_real(v) and 0 <= v < 1, c, name, v, "a number in [0, 1)")
        check_field(is_finite_real(self.cache_mb) and self.cache_mb >= 0, c, "cache_mb", self.cache_mb,
                    "a finite number >= 0")
        check_field(self.link is None or isinstance(self.link, LinkConfig), c, "link", self.link,
                    "a LinkConfig or None")
        check_field(is_finite_real(self.comm_cost) and self.comm_cost >= 0, c, "comm_cost", self.comm_cost,
                    "a finite number >= 0")
        check_field(not self.observe_route_bytes or self.link is not None, c, "observe_route_bytes",
                    self.observe_route_bytes, "False without a link (set EnvConfig.link: sizes are a link's)")
        own = [s.model for s in (*self.churn.initial, *self.churn.mix) if s.link is not None]
        check_field(not own or self.link is not None, c, "link", self.link,
                    f"a LinkConfig when an AgentSpec has its own link ({sorted(set(own))}): the ego's link model "
                    "and receive budget")
        check_field(self.comm_cost == 0 or self.link is not None, c, "comm_cost", self.comm_cost,
                    "0 without a link (set EnvConfig.link: only a link counts the bytes it would price)")

    def _check_sizes(self) -> None:
        """Counts: ints (no bools), bounded where the env allocates by them."""
        c = "EnvConfig"
        for name, lo, top in (("min_gt_points", 1, None), ("max_agents", 1, MAX_AGENTS), ("max_boxes", 1, MAX_BOXES),
                              ("cache_entries", 0, None)):
            v = getattr(self, name)
            ok = is_int(v) and v >= lo and (top is None or v <= top)
            check_field(ok, c, name, v, f"an int >= {lo}" if top is None else f"an int in [{lo}, {top}]")

    def _check_occupancy_filter(self) -> None:
        v = self.occupancy_filter
        check_field(v is None or (is_finite_real(v) and v > 0), "EnvConfig", "occupancy_filter", v,
                    "None or a number > 0 (ray passes per 0.5 m cell)")
        v = self.pose_check
        check_field(v is None or (is_finite_real(v) and 0 < v <= MAX_POS_STD), "EnvConfig", "pose_check", v,
                    f"None or a number of metres in (0, {MAX_POS_STD:g}]")

    def _check_flags(self) -> None:
        for name in ("observe_features", "observe_route_bytes", "observe_ray_evidence", "agpgo_prior",
                     "agpgo_intermediate"):
            _bool("EnvConfig", name, getattr(self, name))

    def _check_agents(self) -> None:
        """Every initial agent gets a pool id; explicit agent domains exist in the dataset (a model's
        default domain is checked by the env, which reads the zoo cards)."""
        c = "EnvConfig"
        n = len(self.churn.initial)
        check_field(self.max_agents >= n, c, "max_agents", self.max_agents,
                    f">= len(churn.initial) = {n} (each initial agent takes a fresh id; fewer would silently keep "
                    f"{n - self.max_agents} of them out)")
        domains = {s.domain for s in (*self.churn.initial, *self.churn.mix) if s.domain is not None}
        missing = sorted(domains - set(self.dataset.domains))
        check_field(not missing, c, "dataset.domains", self.dataset.domains,
                    f"a superset of the agents' domains {missing}")

    @property
    def frames_per_episode(self) -> int:
        return self.episode_length if self.episode_length is not None else self.dataset.num_frames


def _settings_churn(kinds: tuple[str, ...], noise: PoseNoise) -> ChurnConfig:
    return ChurnConfig(initial=tuple(AgentSpec(m) for m in kinds), leave_out_of_range=False, pose_noise=noise)


def _preset(name: str, noise: PoseNoise) -> ChurnConfig:
    if name == "latent":
        return _settings_churn(("pp-d0-s0", "pp-d1-s1", "pp-d0-s7"), noise)
    if name == "arch":
        return _settings_churn(("pp-d0-s0", "second-d0-s3", "voxelnet-d0-s4"), noise)
    if name == "churn":
        mix = tuple(AgentSpec(m) for m in ("pp-d0-s0", "pp-d1-s1", "pp-d2-s2", "pp-d0-s7", "second-d0-s3",
                                           "voxelnet-d0-s4"))
        return ChurnConfig(initial=(AgentSpec("pp-d0-s0"),), mix=mix, arrival_rate=0.3, mean_lifetime=8.0,
                           leave_out_of_range=True, pose_noise=noise)
    raise ValueError(f"unknown preset {show(name)}; valid: {sorted(PRESETS)}")


ATTACKER_MODEL = "pp-d0-s0"
"""The ``attack`` preset's attacker: the H_P, the collaborator HyDRA fuses at feature level."""


def attack_churn(attack: str | Attack = "spoof", pose_noise: float | PoseNoise = 0.0) -> ChurnConfig:
    """``latent``'s collaborators with the H_P lying by ``attack`` (a kind of :data:`ATTACK_KINDS`
    with its defaults, or an :class:`Attack`), joining in an order drawn at each reset: one attacker
    among three collaborators, the issue-31 setting."""
    if isinstance(attack, str):
        check_field(attack in ATTACK_KINDS, "attack_churn", "attack", attack, f"one of {list(ATTACK_KINDS)} or an Attack")
        attack = Attack(attack)
    check_field(isinstance(attack, Attack), "attack_churn", "attack", attack, f"one of {list(ATTACK_KINDS)} or an Attack")
    initial = (AgentSpec(ATTACKER_MODEL, attack=attack), AgentSpec("pp-d1-s1"), AgentSpec("pp-d0-s7"))
    return ChurnConfig(initial=initial, leave_out_of_range=False, pose_noise=_preset_noise(pose_noise),
                       shuffle_initial=True)


def with_attackers(churn: ChurnConfig, attacks: tuple[str | Attack, ...], share: float,
                   models: tuple[str, ...] | None = None) -> ChurnConfig:
    """``churn`` with liars in its arrival mix: every kind of ``churn.mix`` (or only those whose model
    is in ``models``) also arrives lying by each of ``attacks`` (kinds of :data:`ATTACK_KINDS` with
    their defaults, or :class:`Attack`), so that a share ``share`` of arrivals (in (0, 1)) lies,
    spread over the lying kinds by their weights and evenly over the attacks; the initial agents
    stay honest. How a router is trained with attackers it must notice (issue 31)."""
    check_field(isinstance(churn, ChurnConfig) and bool(churn.mix), "with_attackers", "churn", churn,
                "a ChurnConfig with a non-empty mix")
    check_field(isinstance(attacks, tuple) and len(attacks) > 0, "with_attackers", "attacks", attacks,
                f"a non-empty tuple of {list(ATTACK_KINDS)} or Attack")
    made = []
    for a in attacks:
        check_field(isinstance(a, Attack) or a in ATTACK_KINDS, "with_attackers", "attacks", a,
                    f"one of {list(ATTACK_KINDS)} or an Attack")
        made.append(a if isinstance(a, Attack) else Attack(a))
    check_field(is_finite_real(share) and 0 < share < 1, "with_attackers", "share", share, "a number in (0, 1)")
    in_mix = sorted({s.model for s in churn.mix})
    check_field(models is None or (isinstance(models, tuple) and len(models) > 0
                                   and all(isinstance(m, str) and m in in_mix for m in models)),
                "with_attackers", "models", models, f"None or a non-empty tuple of the mix's models {in_mix}")
    lying = tuple(s for s in churn.mix if models is None or s.model in models)
    total, lying_total = sum(s.weight for s in churn.mix), sum(s.weight for s in lying)
    liar_weight = total * share / (1 - share)  # liars' total weight, so that liars / all = share
    liars = tuple(replace(s, attack=a, weight=liar_weight * s.weight / lying_total / len(made))
                  for a in made for s in lying)
    return replace(churn, mix=(*churn.mix, *liars))


PRESETS: tuple[str, ...] = ("arch", "attack", "churn", "latent")
"""Names accepted by :func:`make_config` and ``hydra_env.parallel_env(preset=...)``."""


def make_config(preset: str = "latent", pose_noise: float | PoseNoise = 0.0, *, attack: str | Attack | None = None,
                **overrides: Any) -> EnvConfig:
    """The ``EnvConfig`` of a preset, with the paper's ``sigma`` (or a full PoseNoise) on every
    collaborator and any EnvConfig field overridden by keyword (``dataset=...``, ``max_boxes=...``);
    ``attack``: the ``attack`` preset's attack (:func:`attack_churn`; default a spoofer).

    ``pose_noise`` is a number in [0, ``MAX_POS_STD``] (metres and degrees) or a ``PoseNoise``;
    ``None``, strings, bools and sequences are refused with a ``ValueError`` naming it."""
    if not isinstance(preset, str) or preset not in PRESETS:
        raise ValueError(f"unknown preset {show(preset)}; valid: {sorted(PRESETS)}")
    noise = _preset_noise(pose_noise)
    unknown = sorted(set(overrides) - set(EnvConfig.__dataclass_fields__))
    if unknown:
        raise ValueError(f"unknown EnvConfig field(s) {unknown}; valid: {sorted(EnvConfig.__dataclass_fields__)}")
    if attack is not None and preset != "attack":
        raise ValueError(f"make_config: attack={show(attack)} is the 'attack' preset's; got preset {preset!r} (give "
                         "an AgentSpec(attack=...) in a ChurnConfig instead)")
    if preset == "attack":
        churn = overrides.pop("churn", None) or attack_churn("spoof" if attack is None else attack, noise)
    else:
        churn = overrides.pop("churn", None) or _preset(preset, noise)
    return EnvConfig(churn=churn, **overrides)


def _preset_noise(pose_noise: Any) -> PoseNoise:
    """The preset's ``PoseNoise`` from ``make_config``'s ``pose_noise`` (a sigma or a PoseNoise)."""
    if isinstance(pose_noise, PoseNoise):
        return pose_noise
    top = min(MAX_POS_STD, MAX_ROT_STD)
    if not (is_finite_real(pose_noise) and 0 <= pose_noise <= top):
        raise ValueError(f"pose_noise must be a number in [0, {top:g}] (the paper's sigma: metres and degrees) "
                         f"or a PoseNoise; got {show(pose_noise)} ({type(pose_noise).__name__})")
    return PoseNoise.sigma(float(pose_noise))
