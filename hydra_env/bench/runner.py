"""Benchmark runner: policies x presets x pose noise x seeds, in parallel worker processes.

A *job* is one (preset, noise, seed): a worker builds the env once and plays the same episode
(same sequence, same agents, same noise draws: ``reset(seed=...)`` fixes all of it) with every
policy in turn, so the perception cache is shared across policies and the comparison is paired.
Each step's final and ground-truth boxes come back to the parent, which accumulates AP per
(preset, noise, policy) over all seeds (the HEAL protocol needs every frame's detections).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from typing import Any

import numpy as np

from hydra_env.bench.policies import PolicySpec
from hydra_env.data.synthetic import DatasetConfig
from hydra_env.metrics import APTable, DetectionAccumulator

__all__ = ["BENCH_DATA_SEED", "EpisodeResult", "Job", "StepRecord", "accumulate", "run_job", "run_jobs"]

BENCH_DATA_SEED = 4242
"""Dataset seed of the benchmark's scenes (neither the detectors' training nor validation split)."""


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


@dataclass
class EpisodeResult:
    job: Job
    policy: str
    steps: list[StepRecord] = field(default_factory=list)
    wall_s: float = 0.0


def _dataset(job: Job) -> DatasetConfig:
    from dataclasses import replace

    from hydra_env.world.scenario import ScenarioConfig

    return DatasetConfig(seed=BENCH_DATA_SEED, num_sequences=job.seed + 1, num_frames=job.frames,
                         domains=("d0", "d1", "d2"), scenario=replace(ScenarioConfig(), **dict(job.scenario)))


def run_job(job: Job) -> list[EpisodeResult]:
    """Play ``job``'s episode once per policy (in this process)."""
    import hydra_env
    from policies.base import public_infos

    env = hydra_env.parallel_env(job.preset, pose_noise=job.noise, dataset=_dataset(job), **dict(job.overrides))
    out = []
    for spec in job.policies:
        policy = spec.build()
        result = EpisodeResult(job, spec.name)
        t0 = time.perf_counter()
        obs, infos = env.reset(seed=job.seed, options={"sequence": job.seed})
        policy.reset(env)
        while env.agents:
            kinds = {a: infos[a]["truth"]["kind"] for a in env.agents if a != "ego"}
            live = set(env.agents)  # obs/infos also hold the last entries of agents that just left
            actions = policy.act({a: o for a, o in obs.items() if a in live},
                                 public_infos({a: i for a, i in infos.items() if a in live}))
            explain = policy.explain() if hasattr(policy, "explain") else {}
            obs, rewards, _, _, infos = env.step(actions)
            last = env.last
            ego = infos.get("ego", {})
            result.steps.append(StepRecord(
                final=(last.final.boxes.astype(np.float32), last.final.scores.astype(np.float32),
                       last.final.labels.astype(np.int8)),
                gt=(last.gt.boxes.astype(np.float32), last.gt.labels.astype(np.int8)),
                step_ms=float(last.timings_ms.get("step_total", 0.0)), collaborators=len(last.routes),
                routes={a: r.name for a, r in last.routes.items()}, kinds=kinds,
                domain_scores=dict(explain.get("domain_scores", {})),
                iterations={k: int(v) for k, v in ego.get("alignment_iterations", {}).items()},
                reward=float(rewards.get("ego", 0.0))))
        result.wall_s = time.perf_counter() - t0
        out.append(result)
    return out


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def run_jobs(jobs: Sequence[Job], workers: int = 1, progress: Callable[[int], None] | None = None) -> list[EpisodeResult]:
    """Every job, in ``workers`` processes (spawned, one torch thread each) or inline when 1."""
    results: list[EpisodeResult] = []
    if workers <= 1:
        for job in jobs:
            results.extend(run_job(job))
            if progress:
                progress(1)
        return results
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"), initializer=_init_worker) as pool:
        for episode in pool.map(run_job, jobs):
            results.extend(episode)
            if progress:
                progress(1)
    return results


def accumulate(results: Sequence[EpisodeResult], key: Callable[[EpisodeResult], Any]) -> dict[Any, APTable]:
    """AP tables of the episodes grouped by ``key(result)``, every step's frame accumulated."""
    accs: dict[Any, DetectionAccumulator] = {}
    for r in results:
        acc = accs.setdefault(key(r), DetectionAccumulator())
        for s in r.steps:
            acc.add_frame(s.final[0], s.final[1], s.final[2], s.gt[0], s.gt[1])
    return {k: a.table() for k, a in accs.items()}


def default_workers() -> int:
    return max(1, min(4, os.cpu_count() or 1))


def job_record(job: Job) -> dict[str, Any]:
    d = asdict(job)
    d["policies"] = [p.name for p in job.policies]
    return d
