"""Lockstep play of a bench job (hydra_env/bench/jobs.py): the same records as playing the policies
one after the other, with each frame's messages computed once for all of them."""

from __future__ import annotations

from dataclasses import asdict, replace
from typing import Any

import numpy as np
import pytest

from hydra_env.bench.jobs import Job, StepRecord, job_envs, run_job
from hydra_env.bench.policy_strings import parse_policy

POLICIES = ("late", "intermediate", "hydra")


def _job(policies: tuple[str, ...] = POLICIES, frames: int = 4, preset: str = "latent", noise: float = 0.4) -> Job:
    return Job(preset, noise, 0, frames, tuple(parse_policy(p) for p in policies))


def _plain(step: StepRecord) -> dict[str, Any]:
    """A record as comparable data, its timing left out (timings differ between any two runs)."""
    d = asdict(step)
    del d["step_ms"]
    return d


def _same(a: Any, b: Any) -> bool:
    """Equal, arrays bit for bit (dtype and shape included)."""
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def test_lockstep_gives_the_sequential_records() -> None:
    """Every policy's steps are those of the sequential play (the bench before lockstep), but for timings."""
    job = _job()
    lock, seq = run_job(job), run_job(job, play="sequential")
    assert [r.policy for r in lock] == [r.policy for r in seq] == list(POLICIES)
    for a, b in zip(lock, seq):
        assert len(a.steps) == len(b.steps) == job.frames
        for t, (x, y) in enumerate(zip(a.steps, b.steps)):
            assert _same(_plain(x), _plain(y)), (a.policy, t)
        assert a.wall_s > 0 and all(s.step_ms > 0 for s in a.steps)
    assert any(s.routes[a] == "INTERMEDIATE" for s in lock[2].steps for a in s.routes)  # hydra fused features


def test_lockstep_shares_one_cache_and_computes_each_message_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """With a cache bounded to about two frames, lockstep still computes every message once (the
    policies of a frame run back to back); sequential play recomputes them for every policy."""
    from hydra_env.env.cache import LRUCache

    stored: list[Any] = []
    held: list[int] = []
    store = LRUCache._store

    def spy(self: LRUCache, key: Any, value: Any) -> Any:
        out = store(self, key, value)
        stored.append(key)
        held.append(self.stats.nbytes)
        return out

    monkeypatch.setattr(LRUCache, "_store", spy)
    job, bound = _job(frames=4), 48.0
    envs = job_envs(job, cache_mb=bound)
    assert all(e.messages is envs[0].messages for e in envs) and envs[0].messages.cache.max_bytes == bound * 2**20
    stored.clear()
    run_job(job, cache_mb=bound)
    messages = [k for k in stored if k[0] == "message"]
    assert len(messages) == len(set(messages)) == 4 * 4  # each (frame, agent, model, domain) once: 4 frames x 4 agents
    assert max(held) <= (bound + 8) * 2**20  # the bound (at most the newest entry above it)
    stored.clear()
    run_job(job, play="sequential", cache_mb=bound)
    again = [k for k in stored if k[0] == "message"]
    assert len(again) == len(POLICIES) * len(set(again))  # the LRU's worst case: every policy recomputes


def test_envs_with_other_settings_get_their_own_cache() -> None:
    """A policy with env settings of its own (heal: aligners) shares no cache with the others, nor
    does its env see their state; two such policies share theirs; every env has its own state."""
    job = _job(("late", "heal", "hydra_heal", "hydra"), frames=2, preset="arch", noise=0.0)
    envs = job_envs(job)
    late, heal, hydra_heal, hydra = envs
    assert late.messages is hydra.messages and heal.messages is hydra_heal.messages
    assert late.messages is not heal.messages and heal.messages.aligner_names
    assert late.source is heal.source  # one frame source: the same world
    assert len({id(e) for e in envs}) == 4 and len({id(e.churn) for e in envs}) == 4


def test_a_job_or_policy_cache_mb_wins_and_play_is_checked() -> None:
    job = replace(_job(("late",), frames=2), overrides=(("cache_mb", 100.0),))
    assert job_envs(job, cache_mb=24.0)[0].messages.cache.max_bytes == 100 * 2**20
    with pytest.raises(ValueError, match="play must be one of"):
        run_job(job, play="parallel")


def test_caches_are_sized_to_the_worker_budget() -> None:
    """Each cache gets what its play needs, at most an equal share of the budget beyond the base."""
    from hydra_env.bench.jobs import FRAME_CACHE_MB, LINKED_CACHE_MB, WORKER_BASE_MB, cache_sizes
    from hydra_env.comm.link import LinkConfig
    from hydra_env.config import make_config

    free, linked = make_config("latent"), make_config("latent", link=LinkConfig())
    assert cache_sizes({"a": free, "b": linked}) == {"a": FRAME_CACHE_MB, "b": LINKED_CACHE_MB}
    assert cache_sizes({k: linked for k in "abcd"}, WORKER_BASE_MB + 400) == {k: 100.0 for k in "abcd"}
    with pytest.raises(ValueError, match="leaves 5 MB for each of the job's 2 message caches"):
        cache_sizes({"a": free, "b": free}, WORKER_BASE_MB + 10)
