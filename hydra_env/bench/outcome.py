"""What a worker returns for one job: every policy's episode and what the job cost to run.

:func:`execute_job` is the one function every engine runs in its workers (a process of the pool,
a Ray task, or the driver itself), so the engines differ only in scheduling.
"""

from __future__ import annotations

import gc
import os
import resource
import socket
import sys
import time
from dataclasses import dataclass, field

from hydra_env.bench.jobs import EpisodeResult, Job, run_job

__all__ = ["JobCost", "JobOutcome", "execute_job", "prepare_worker"]


@dataclass(frozen=True)
class JobCost:
    """Resources of one job in its worker: CPU seconds (user + system), the worker process's peak
    RSS so far (MB; a worker that ran bigger jobs before reports their peak) and wall seconds."""

    cpu_s: float
    peak_rss_mb: float
    wall_s: float
    host: str = ""
    pid: int = 0


@dataclass
class JobOutcome:
    """Job number ``index`` of the sweep: its episodes (one per policy, in the job's order) and cost."""

    index: int
    episodes: list[EpisodeResult] = field(default_factory=list)
    cost: JobCost = JobCost(0.0, 0.0, 0.0)


def _peak_rss_mb() -> float:
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1024 * 1024) if sys.platform == "darwin" else rss / 1024  # bytes on macOS, KiB on Linux


def prepare_worker() -> None:
    """Process settings of a bench worker: the allocator tuning and one torch thread (idempotent)."""
    from hydra_env.runtime import tune_allocator

    tune_allocator()
    import torch

    if torch.get_num_threads() != 1:
        torch.set_num_threads(1)


def execute_job(index: int, job: Job) -> JobOutcome:
    """Run ``job`` here (:func:`~hydra_env.bench.jobs.run_job`) and measure its cost. The job's envs
    are collected before the next job (they hold reference cycles, and their models and buffers
    would otherwise wait for the garbage collector, adding to the next job's peak RSS)."""
    usage0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    episodes = run_job(job)
    gc.collect()
    usage1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (usage1.ru_utime - usage0.ru_utime) + (usage1.ru_stime - usage0.ru_stime)
    cost = JobCost(cpu_s=cpu, peak_rss_mb=_peak_rss_mb(), wall_s=time.perf_counter() - t0,
                   host=socket.gethostname(), pid=os.getpid())
    return JobOutcome(index, episodes, cost)
