"""What a benchmark job is and how one is played: ``Job``, its episodes' records, the world seeds.

A *job* is one (preset, noise, world, seed): a worker plays the same episode (same sequence, same
agents, same noise draws: ``reset(seed=...)`` fixes all of it) with every policy, in lockstep (one
env per policy, frame by frame, the envs sharing their message cache: :func:`run_job`), so each
frame's messages are computed once and the comparison is paired. The *world* is the dataset seed
of the scenes (``BENCH_DATA_SEED + w``, ``--worlds``), the *seed* the sequence index inside it.
Each step's final and ground-truth boxes come back to the driver, which pools AP per (preset,
noise, tag, policy) over all episodes (the HEAL protocol needs every frame's detections) and
bootstraps it over episodes (:mod:`hydra_env.bench.intervals`). A step's ``step_ms`` is the env's
``step_total`` of that policy's step as played (``docs/benchmarks.md``, "Bench memory and lockstep").
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from hydra_env.bench.policy_strings import PolicySpec
from hydra_env.data.synthetic import DatasetConfig
from hydra_env.metrics import APTable, DetectionAccumulator
from hydra_env.training.config import TRAIN_DATA_SEED, VAL_DATA_SEED  # torch-free

__all__ = ["BENCH_DATA_SEED", "FRAME_CACHE_MB", "HELDOUT_WORLD_SEEDS", "LINKED_CACHE_MB", "PLAY_MODES",
           "RESERVED_DATA_SEEDS", "WORKER_BASE_MB", "WORKER_MEMORY_MB", "EpisodeResult", "Job", "StepRecord",
           "accumulate", "cache_sizes", "job_envs", "job_record", "recorded_source", "reset_seed", "run_job",
           "world_seeds"]

BENCH_DATA_SEED = 4242
"""Dataset seed of the benchmark's first world (neither the detectors' training nor validation split)."""

RESERVED_DATA_SEEDS: dict[int, str] = {
    0: "the router's training (policies/train_router.py data_seed) and the env's default dataset",
    TRAIN_DATA_SEED: "the detectors' training split (TRAIN_DATA_SEED)",
    VAL_DATA_SEED: "the detectors' validation split (VAL_DATA_SEED)",
    **{s: "the calibration of AG-PGO's anchor_std (worlds 8101..8103)" for s in range(8101, 8104)},
}
"""Dataset seeds the bench must never play: models were trained, validated or calibrated on them."""

HELDOUT_WORLD_SEEDS = tuple(range(7001, 7011))
"""World seeds no model or operator was tuned on, where ``docs/results.md`` checks the acceptance
figures (``hydra-env bench --first-world 7001``); the default bench worlds (4242, ...) are others."""


def world_seeds(worlds: int, first: int = BENCH_DATA_SEED) -> tuple[int, ...]:
    """Dataset seeds of ``worlds`` bench worlds: ``first + w`` for ``w < worlds``.

    Raises ``ValueError`` (naming ``--worlds`` / ``--first-world``) when ``worlds < 1`` or when a
    world would reuse a seed of :data:`RESERVED_DATA_SEEDS` (results there would not be held out).
    """
    if isinstance(worlds, bool) or not isinstance(worlds, (int, np.integer)) or worlds < 1:
        raise ValueError(f"--worlds must be an integer >= 1; got {worlds!r}")
    if isinstance(first, bool) or not isinstance(first, (int, np.integer)) or first < 0:
        raise ValueError(f"--first-world must be an integer >= 0; got {first!r}")
    seeds = tuple(int(first) + w for w in range(int(worlds)))
    clash = [s for s in seeds if s in RESERVED_DATA_SEEDS]
    if clash:
        limit = clash[0] - first
        hint = f"use --worlds <= {limit}" if limit > 0 else "choose another --first-world"
        raise ValueError(f"--worlds {worlds} from --first-world {first} would play dataset seed {clash[0]}, reserved "
                         f"for {RESERVED_DATA_SEEDS[clash[0]]}; {hint}")
    return seeds


@dataclass(frozen=True)
class Job:
    """One episode setting played by every policy."""

    preset: str
    noise: float
    seed: int
    frames: int
    policies: tuple[PolicySpec, ...]
    overrides: tuple[tuple[str, Any], ...] = ()  # extra EnvConfig fields (e.g. churn for scalability)
    tag: str = ""  # experiment label (e.g. number of collaborators)
    scenario: tuple[tuple[str, Any], ...] = ()  # ScenarioConfig fields of the episode's world (e.g. more CAVs)
    world: int = BENCH_DATA_SEED  # dataset seed of the scenes; ``seed`` is the sequence index inside it
    data: tuple[str, ...] = ()  # a recorded dataset (root, format, split) instead of the generated world

    def __post_init__(self) -> None:
        if self.world in RESERVED_DATA_SEEDS:
            raise ValueError(f"Job.world {self.world} is reserved for {RESERVED_DATA_SEEDS[self.world]}")
        if self.data and (len(self.data) != 3 or self.scenario):
            raise ValueError(f"Job.data must be (root, format, split) and excludes a generated scenario; got "
                             f"{self.data!r} with scenario {self.scenario!r}")


@dataclass
class StepRecord:
    """One step of one policy: what the AP needs, timing, and routing by true kind."""

    final: tuple[np.ndarray, np.ndarray, np.ndarray]
    gt: tuple[np.ndarray, np.ndarray]
    step_ms: float
    collaborators: int
    routes: dict[str, str]  # agent -> route name
    kinds: dict[str, str]  # agent -> true kind (analysis only; policies never see it)
    domain_scores: dict[str, float]
    iterations: dict[str, int]
    reward: float
    mbit: float | None = None  # Mbit the ego received (under links; None without)
    attacks: dict[str, str] = field(default_factory=dict)  # attacker -> its attack (truth; empty: all honest)
    suspicion: dict[str, float] = field(default_factory=dict)  # agent -> a defense's score (explain()["suspicion"])


@dataclass
class EpisodeResult:
    job: Job
    policy: str
    steps: list[StepRecord] = field(default_factory=list)
    wall_s: float = 0.0


def _dataset(job: Job) -> DatasetConfig:
    from dataclasses import replace

    from hydra_env.world.scenario import ScenarioConfig

    return DatasetConfig(seed=job.world, num_sequences=job.seed + 1, num_frames=job.frames,
                         domains=("d0", "d1", "d2"), scenario=replace(ScenarioConfig(), **dict(job.scenario)))


def reset_seed(job: Job) -> int:
    """The env's ``reset`` seed of ``job`` (agents drawn, pose-noise draws).

    The first world keeps the sequence index (so ``--worlds 1`` replays the bench's earlier
    episodes exactly); other worlds derive theirs from (world, seed), so their noise draws are
    independent of the first world's rather than the same stream on other scenes.
    """
    if job.world == BENCH_DATA_SEED:
        return job.seed
    return int(np.random.SeedSequence([job.world, job.seed]).generate_state(1, dtype=np.uint32)[0])


def recorded_source(data: Sequence[str]) -> Any:
    """The frame source of a recorded dataset ``(root, format, split)`` (``hydra-env bench --data``)."""
    from hydra_env.data.formats import open_dataset

    root, fmt, split = data
    return open_dataset(root, fmt, split)


PLAY_MODES = ("lockstep", "sequential")
"""How :func:`run_job` plays a job's policies: ``lockstep`` (frame by frame, one env per policy, the
message caches shared) or ``sequential`` (one episode after the other; the reference that lockstep
must reproduce record for record, timings aside)."""

WORKER_MEMORY_MB = 2048.0
"""The memory budget of one bench worker (MB of peak RSS) that :func:`job_envs` sizes the message
caches of a job to: what is left of it beside :data:`WORKER_BASE_MB`, shared by the job's caches,
each at most what its play needs (:data:`FRAME_CACHE_MB`, :data:`LINKED_CACHE_MB`). Figures behind
these constants: ``docs/benchmarks.md``, "Bench memory and lockstep"."""

WORKER_BASE_MB = 640.0
"""A bench worker's peak RSS outside the message caches: about 530 MB measured on the ``main``
experiment's ``arch`` jobs (three caches; the interpreter with torch and numpy imported, 230 MB,
each cache's models, and the allocator's heap: the forward passes' working set and its free pages
up to the heap trimmer's slack), plus a margin."""

FRAME_CACHE_MB = 128.0
"""A job's message cache without links: under lockstep every policy fuses frame t within one round,
so it needs only frame t and the next frame's observation (an ``arch`` frame: about 30 MB; eight
collaborators: about 45 MB)."""

LINKED_CACHE_MB = 384.0
"""A job's message cache under links (``EnvConfig.link``): a late message fuses its sender's frame
t - d, and a dense map at 27 Mbps arrives 10-11 frames late, so the cache must keep a dozen frames
(12 ``arch`` frames)."""


def run_job(job: Job, play: str = "lockstep", cache_mb: float | None = None,
            memory_mb: float = WORKER_MEMORY_MB) -> list[EpisodeResult]:
    """Play ``job``'s episode once per policy (in this process): on the generated world of
    ``job.world``, or on sequence ``job.seed`` of the recorded dataset ``job.data``; results in the
    job's policy order.

    ``play="lockstep"`` (the default) gives every policy an env of its own and steps them frame by
    frame, the envs sharing message caches (:func:`job_envs`), so each frame's messages are computed
    once for all policies and can be evicted when the round has passed: the caches stay small
    (``cache_mb`` each, by default sized to the worker's ``memory_mb``: :func:`cache_sizes`) where
    replaying the episode policy after policy cycled through more frames than the cache held and
    recomputed every message. The caches are emptied when the job ends, so a worker's memory does
    not carry one job's frames into the next.

    ``play="sequential"`` plays the episodes one after the other on one env per distinct
    ``PolicySpec.env`` (the bench before lockstep; ``cache_mb`` default: EnvConfig's). Both give the
    same records but for timings (``tests/test_bench_lockstep.py``); a job or policy that sets
    ``cache_mb`` keeps its value."""
    if play not in PLAY_MODES:
        raise ValueError(f"run_job: play must be one of {PLAY_MODES}; got {play!r}")
    if play == "sequential":
        return _run_sequential(job, cache_mb)
    envs = job_envs(job, cache_mb, memory_mb)
    try:
        players = [_Player(env, job, spec) for env, spec in zip(envs, job.policies)]
        for p in players:
            p.start()
        while any(p.live for p in players):
            for p in players:  # one frame of every policy, in the job's order
                if p.live:
                    p.step()
        return [p.result for p in players]
    finally:
        _empty_caches(envs)


def _empty_caches(envs: Sequence[Any]) -> None:
    """Drop every cached product of ``envs``' message caches. Why: an env lives on in reference
    cycles until the garbage collector runs, which memory maps do not prompt (few Python objects),
    so a worker's RSS grew job after job (to 6.3 GB on ``main``) without this."""
    for messages in {id(e.messages): e.messages for e in envs}.values():
        messages.cache.clear()
        messages.stage1_cache.clear()


def _run_sequential(job: Job, cache_mb: float | None) -> list[EpisodeResult]:
    """Each policy's whole episode in turn, on one env per distinct ``PolicySpec.env`` (each with its
    own message cache of ``cache_mb``)."""
    envs: dict[tuple[tuple[str, Any], ...], Any] = {}
    out = []
    for spec in job.policies:
        if spec.env not in envs:
            envs[spec.env] = _build_env(job, spec.env, cache_mb)
        player = _Player(envs[spec.env], job, spec)
        player.start()
        while player.live:
            player.step()
        out.append(player.result)
    _empty_caches(list(envs.values()))
    return out


def _build_env(job: Job, policy_env: tuple[tuple[str, Any], ...], cache_mb: float | None = None) -> Any:
    """The env of ``job`` with ``policy_env``'s EnvConfig fields (which must not clash with the
    job's), with a frame source and message cache of its own."""
    recorded = _job_source(job)
    return _make_env(_env_config(job, policy_env, cache_mb, recorded), recorded)


def job_envs(job: Job, cache_mb: float | None = None, memory_mb: float = WORKER_MEMORY_MB) -> list[Any]:
    """One env per policy of ``job`` (its ``PolicySpec.env`` settings applied), in policy order.

    Envs whose message caches would compute the same products (same frames, ego model, zoo, score
    threshold, aligners, message store and device: :func:`_cache_key`) share one ``MessageCache``,
    made by the first of them with ``cache_mb`` MB, by default the share of ``memory_mb`` that
    :func:`cache_sizes` gives it (a job or policy that sets ``cache_mb`` keeps its own); envs of
    equal datasets share one frame source. Why: lockstep play (:func:`run_job`) then computes each
    frame's messages once per cache instead of once per policy, and the models load once per cache.
    A cache of other aligners or another ego model (``heal``, ``e2e``) takes its scans and detector
    messages from the first cache that can serve them (``MessageCache(products=)``): each scan is
    ray-cast and encoded once per job."""
    from hydra_env.env.messages import cache_for_config, serves_products

    recorded = _job_source(job)
    sources: list[tuple[Any, Any]] = []  # (dataset config, source): DatasetConfig need not hash
    plan = []
    for spec in job.policies:
        cfg = _env_config(job, spec.env, None, recorded)
        source = recorded if recorded is not None else next((s for d, s in sources if d == cfg.dataset), None)
        if source is None:
            source = _generated_source(cfg)
            sources.append((cfg.dataset, source))
        plan.append((spec, cfg, source, _cache_key(cfg, source)))
    firsts = {key: cfg for _, cfg, _, key in reversed(plan)}  # the config of each cache's first env
    sizes = {key: cache_mb for key in firsts} if cache_mb is not None else cache_sizes(firsts, memory_mb)
    caches: dict[tuple[Any, ...], Any] = {}
    envs = []
    for spec, _, source, key in plan:
        cfg = _env_config(job, spec.env, sizes[key], recorded)
        messages = caches.get(key)
        if messages is None:  # a new cache: its scans and messages from an earlier one where it can
            products = next((c for c in caches.values() if serves_products(c, cfg, source)), None)
            messages = None if products is None else cache_for_config(cfg, source, products)
        env = _make_env(cfg, source, messages)
        caches.setdefault(key, env.messages)
        envs.append(env)
    return envs


def cache_sizes(configs: dict[Any, Any], memory_mb: float = WORKER_MEMORY_MB) -> dict[Any, float]:
    """MB of each message cache of a job (``configs``: cache -> the EnvConfig it is made with):
    what its play needs (:data:`LINKED_CACHE_MB` under links, else :data:`FRAME_CACHE_MB`), at most
    an equal share of ``memory_mb`` beyond :data:`WORKER_BASE_MB`. ``ValueError`` when that share
    is under 16 MB (a budget too small for the bench: name a larger one)."""
    if not configs:
        return {}
    share = (float(memory_mb) - WORKER_BASE_MB) / len(configs)
    if not share >= 16.0:
        raise ValueError(f"a worker memory budget of {memory_mb!r} MB leaves {share:.0f} MB for each of the job's "
                         f"{len(configs)} message caches beside {WORKER_BASE_MB:.0f} MB of models and heap; "
                         f"give at least {WORKER_BASE_MB + 16 * len(configs):.0f} MB")
    return {key: min(LINKED_CACHE_MB if cfg.link is not None else FRAME_CACHE_MB, share)
            for key, cfg in configs.items()}


def _cache_key(cfg: Any, source: Any) -> tuple[Any, ...]:
    """What a ``MessageCache`` computes from (beside its size; what ``HydraParallelEnv`` checks of a
    shared one): envs with equal keys may share one."""
    from hydra_env.env.messages import message_cache_settings

    return (id(source), *message_cache_settings(cfg).values())


def _env_config(job: Job, policy_env: tuple[tuple[str, Any], ...], cache_mb: float | None, recorded: Any) -> Any:
    """The EnvConfig of ``job`` with ``policy_env``'s fields (which must not clash with the job's)
    and the message cache's ``cache_mb`` (unless one of them sets it; None: the config's default);
    ``recorded``: the job's recorded dataset (:func:`_job_source`) or None."""
    from hydra_env.config import make_config

    overrides = dict(job.overrides)
    clash = sorted(set(overrides) & {k for k, _ in policy_env})
    if clash:
        raise ValueError(f"job overrides {clash} clash with a policy's own env settings {dict(policy_env)}")
    overrides.update(policy_env)
    if cache_mb is not None:
        overrides.setdefault("cache_mb", float(cache_mb))
    if recorded is not None:
        return make_config(job.preset, job.noise, dataset=recorded.config,
                           episode_length=min(job.frames, recorded.sequence_length(job.seed)), **overrides)
    return make_config(job.preset, job.noise, dataset=_dataset(job), **overrides)


def _job_source(job: Job) -> Any:
    """The recorded dataset of ``job`` (None for a generated world, which the env makes from its config)."""
    return recorded_source(job.data) if job.data else None


def _generated_source(cfg: Any) -> Any:
    """The synthetic world of ``cfg.dataset`` (what an env without a source builds for itself)."""
    from hydra_env.data.synthetic import SyntheticDataset

    return SyntheticDataset(cfg.dataset)


def _make_env(cfg: Any, source: Any, messages: Any = None) -> Any:
    """The env of ``cfg`` on ``source`` (None: its own synthetic world), sharing ``messages`` if given."""
    from hydra_env.env.factory import make_parallel_env

    return make_parallel_env(config=cfg, source=source, messages=messages)


class _Player:
    """One policy's episode of a job in progress: its env, the policy, the records so far and the
    observations it acts on next. ``wall_s`` of the result sums the time spent in this episode's
    reset and steps only (under lockstep the other policies' steps interleave)."""

    def __init__(self, env: Any, job: Job, spec: PolicySpec) -> None:
        self.env, self.job = env, job
        self.policy = spec.build()
        self.result = EpisodeResult(job, spec.name)
        self.obs: dict[str, Any] = {}
        self.infos: dict[str, Any] = {}

    @property
    def live(self) -> bool:
        """Whether the episode has steps left."""
        return bool(self.env.agents)

    def start(self) -> None:
        """Reset the env to the job's episode (seed and sequence) and the policy to the env."""
        t0 = time.perf_counter()
        self.obs, self.infos = self.env.reset(seed=reset_seed(self.job), options={"sequence": self.job.seed})
        self.policy.reset(self.env)
        self.result.wall_s += time.perf_counter() - t0

    def step(self) -> None:
        """Act on the current frame and record the step."""
        from hydra_env.env.public import public_infos
        from hydra_env.env.types import EGO

        t0 = time.perf_counter()
        env, infos = self.env, self.infos
        kinds = {a: infos[a]["truth"]["kind"] for a in env.agents if a != EGO}
        attacks = {a: infos[a]["truth"]["attack"] for a in env.agents if a != EGO and infos[a]["truth"].get("attack")}
        live = set(env.agents)  # obs/infos also hold the last entries of agents that just left
        actions = self.policy.act({a: o for a, o in self.obs.items() if a in live},
                                  public_infos({a: i for a, i in infos.items() if a in live}))
        explain = self.policy.explain() if hasattr(self.policy, "explain") else {}
        self.obs, rewards, _, _, self.infos = env.step(actions)
        self.result.steps.append(_step_record(env.last, self.infos.get(EGO, {}), float(rewards.get(EGO, 0.0)),
                                              kinds, explain, attacks))
        self.result.wall_s += time.perf_counter() - t0


def _step_record(last: Any, ego_info: dict[str, Any], reward: float, kinds: dict[str, str],
                 explain: dict[str, Any], attacks: dict[str, str] | None = None) -> StepRecord:
    """What the report keeps of one step: the env's ``last`` step, the ego's info and reward, the
    collaborators' true kinds and attacks, and the policy's ``explain()`` (its domain scores and a
    defense's ``suspicion`` per agent)."""
    return StepRecord(
        final=(last.final.boxes.astype(np.float32), last.final.scores.astype(np.float32),
               last.final.labels.astype(np.int8)),
        gt=(last.gt.boxes.astype(np.float32), last.gt.labels.astype(np.int8)),
        step_ms=float(last.timings_ms.get("step_total", 0.0)), collaborators=len(last.routes),
        routes={a: r.name for a, r in last.routes.items()}, kinds=kinds,
        domain_scores=dict(explain.get("domain_scores", {})),
        iterations={k: int(v) for k, v in ego_info.get("alignment_iterations", {}).items()},
        reward=reward, mbit=float(ego_info["comm"]["mbit_received"]) if "comm" in ego_info else None,
        attacks=dict(attacks or {}), suspicion={a: float(v) for a, v in explain.get("suspicion", {}).items()})


def accumulate(results: Sequence[EpisodeResult], key: Callable[[EpisodeResult], Any]) -> dict[Any, APTable]:
    """AP tables of the episodes grouped by ``key(result)``, every step's frame accumulated."""
    accs: dict[Any, DetectionAccumulator] = {}
    for r in results:
        acc = accs.setdefault(key(r), DetectionAccumulator())
        for s in r.steps:
            acc.add_frame(s.final[0], s.final[1], s.final[2], s.gt[0], s.gt[1])
    return {k: a.table() for k, a in accs.items()}


def job_record(job: Job) -> dict[str, Any]:
    """``job`` as plain data for ``results.json`` and the manifest (policies by name)."""
    d = asdict(job)
    d["policies"] = [p.name for p in job.policies]
    return d
