"""ParallelVectorEnv: batched PettingZoo stepping equals one by one, churn handled, atomic, autoreset."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from hydra_env.data import DatasetConfig
from hydra_env.env.factory import make_parallel_env
from hydra_env.env.parallel_vector import ParallelVectorEnv
from hydra_env.env.types import EGO

TINY = DatasetConfig(seed=3, num_sequences=1, num_frames=5, domains=("d0", "d1", "d2"))


def _fns(preset: str, n: int, **kw) -> list:
    return [functools.partial(make_parallel_env, preset, dataset=TINY, **kw) for _ in range(n)]


def _policy_actions(vec: ParallelVectorEnv, step: int) -> dict[str, np.ndarray]:
    """Deterministic routes: LATE / INTERMEDIATE alternating by slot and step, AG-PGO or none."""
    out = {}
    for k, a in enumerate(vec.possible_agents):
        if a == EGO:
            out[a] = np.array([[2 * (step % 2), 0]] * vec.num_envs)
        else:
            out[a] = np.array([1 + (k + step + i) % 2 for i in range(vec.num_envs)])
    return out


def _row(tree, i):
    return {k: _row(v, i) for k, v in tree.items()} if isinstance(tree, dict) else tree[i]


def _equal(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    return np.array_equal(np.asarray(a), np.asarray(b))


def test_batched_churn_equals_one_by_one() -> None:
    """Two churn envs, agents arriving and leaving in each on its own: every live agent's row is the
    single env's observation, reward and truncation; absent agents' rows are zeros and inactive."""
    vec = ParallelVectorEnv(_fns("churn", 2))
    singles = [fn() for fn in _fns("churn", 2)]
    obs, _ = vec.reset(seed=21)
    one = [env.reset(seed=21 + i)[0] for i, env in enumerate(singles)]
    seen_leave = False
    for step in range(TINY.num_frames):
        active = vec.active
        for i, env in enumerate(singles):
            assert sorted(a for a in vec.possible_agents if active[a][i]) == sorted(env.agents)
            for a in vec.possible_agents:
                row = _row(obs[a], i)
                if active[a][i]:
                    assert _equal(row, one[i][a]), (step, i, a)
                elif a not in one[i]:
                    assert all(not np.any(v) for v in row.values()), (step, i, a)
        actions = _policy_actions(vec, step)
        obs, rewards, terms, truncs, _ = vec.step(actions)
        for i, env in enumerate(singles):
            live = list(env.agents)
            o, r, te, tr, _ = env.step({a: actions[a][i] for a in live})
            seen_leave |= bool(set(live) - set(env.agents)) and bool(env.agents)
            for a in live:
                assert rewards[a][i] == r[a] and truncs[a][i] == tr[a] and terms[a][i] == te[a]
            one[i] = o
    assert seen_leave, "the test world should see an agent leave mid-episode"
    vec.close()


def test_next_step_autoreset_and_seeds() -> None:
    vec = ParallelVectorEnv(_fns("latent", 2))
    first, _ = vec.reset(seed=4)
    for step in range(TINY.num_frames):
        _, _, _, truncs, _ = vec.step(_policy_actions(vec, step))
    assert truncs[EGO].all() and not any(vec.active[EGO])
    obs, rewards, _, truncs, infos = vec.step(_policy_actions(vec, 0))  # ignored: both envs reset
    assert vec.active[EGO].all() and not truncs[EGO].any() and not rewards[EGO].any()
    assert [tuple(f) for f in infos[EGO]["frame"]] == [(0, 0), (0, 0)]  # each env at a new episode's first frame
    assert obs[EGO]["detections"].shape == first[EGO]["detections"].shape
    vec.close()


def test_a_rejected_batch_changes_no_env() -> None:
    vec, ref = ParallelVectorEnv(_fns("latent", 2)), ParallelVectorEnv(_fns("latent", 2))
    vec.reset(seed=8)
    ref.reset(seed=8)
    bad = _policy_actions(vec, 0)
    bad[vec.possible_agents[1]] = np.array([1, 7])  # env 1's route is out of range; env 0's is fine
    with pytest.raises(ValueError, match="env 1"):
        vec.step(bad)
    with pytest.raises(ValueError, match="one row per env"):
        vec.step({**_policy_actions(vec, 0), EGO: np.array([[0, 0]])})
    a, b = vec.step(_policy_actions(vec, 0)), ref.step(_policy_actions(ref, 0))
    assert _equal(a[0], b[0]) and _equal(a[1], b[1])
    vec.close()
    ref.close()


def test_bad_arguments() -> None:
    for args, match in ((([],), "non-empty"), ((["x"],), "callable"), ((_fns("latent", 1), "threads"), "mode")):
        with pytest.raises(ValueError, match=match):
            ParallelVectorEnv(*args)
    vec = ParallelVectorEnv(_fns("latent", 1))
    with pytest.raises(RuntimeError, match="before reset"):
        vec.step({})
    with pytest.raises(KeyError, match="unknown agent"):
        vec.single_observation_space("nobody")
    vec.close()


def test_async_equals_sync() -> None:
    sync, spawned = ParallelVectorEnv(_fns("latent", 2)), ParallelVectorEnv(_fns("latent", 2), mode="async", threads=1)
    try:
        assert _equal(sync.reset(seed=2)[0], spawned.reset(seed=2)[0])
        for step in range(2):
            a, b = sync.step(_policy_actions(sync, step)), spawned.step(_policy_actions(spawned, step))
            assert _equal(a[0], b[0]) and _equal(a[1], b[1])
        bad = _policy_actions(spawned, 0)
        bad[EGO] = np.array([[9, 0], [0, 0]])
        with pytest.raises(ValueError, match="env 0"):
            spawned.step(bad)
    finally:
        sync.close()
        spawned.close()

