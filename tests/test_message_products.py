"""A message cache whose scans and messages come from another (MessageCache(products=)): the same
values, each scan cast and encoded once, and refused where the other cache computes them otherwise."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from hydra_env.bench.jobs import Job, job_envs, run_job
from hydra_env.bench.policy_strings import HEAL_ALIGNERS, parse_policy
from hydra_env.data import DatasetConfig, SyntheticDataset
from hydra_env.env.messages import MessageCache, serves_products

TINY = DatasetConfig(seed=5, num_sequences=1, num_frames=2, domains=("d0", "d1", "d2"))


@pytest.fixture(scope="module")
def world() -> SyntheticDataset:
    return SyntheticDataset(TINY)


def _counting(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """Every key any LRU cache stores, in order."""
    from hydra_env.env.cache import LRUCache

    stored: list[Any] = []
    store = LRUCache._store

    def spy(self: LRUCache, key: Any, value: Any) -> Any:
        stored.append(key)
        return store(self, key, value)

    monkeypatch.setattr(LRUCache, "_store", spy)
    return stored


def test_a_served_cache_gives_its_own_values_and_computes_no_scan(world: SyntheticDataset,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    plain = MessageCache(world)
    alone = MessageCache(world, aligners=HEAL_ALIGNERS[:1])  # heal-pp-d0-s7: aligns pp-d0-s7 to the ego
    agent, models = 1, ("pp-d0-s0", "pp-d0-s7")
    own = {m: (alone.message(0, 0, agent, m, "d0"), alone.local_decoding(0, 0, agent, m, "d0")) for m in models}
    own_hits, own_aligned = alone.hit_counts(0, 0, agent, "d0"), alone.adapted(0, 0, agent, "pp-d0-s7", "d0")
    stored = _counting(monkeypatch)
    served = MessageCache(world, aligners=HEAL_ALIGNERS[:1], products=plain)
    for model in models:
        (a, la), b = own[model], served.message(0, 0, agent, model, "d0")
        assert b is plain.message(0, 0, agent, model, "d0")  # the plain cache's object itself
        assert torch.equal(a.features, b.features) and np.array_equal(a.detections.boxes, b.detections.boxes)
        lb = served.local_decoding(0, 0, agent, model, "d0")
        assert np.array_equal(la.boxes, lb.boxes) and np.array_equal(la.scores, lb.scores)
    assert served.frame(0, 0) is plain.frame(0, 0)
    np.testing.assert_array_equal(served.hit_counts(0, 0, agent, "d0"), own_hits)
    assert torch.equal(served.adapted(0, 0, agent, "pp-d0-s7", "d0"), own_aligned)
    scans = [k for k in stored if k[0] == "scan"]
    assert len(scans) == len(set(scans)) == 1  # cast once, by the plain cache
    messages = [k for k in stored if k[0] == "message"]
    assert len(messages) == len(set(messages)) == 2
    # what depends on the ego's aligners stays the served cache's own
    assert served.cache.stats.entries >= 2 and not any(k[0] in ("scan", "message") for k in served.cache._data)


def test_products_are_refused_when_computed_otherwise(world: SyntheticDataset) -> None:
    plain = MessageCache(world)
    with pytest.raises(ValueError, match="its score_threshold differs \\(0.1, this cache 0.3\\)"):
        MessageCache(world, score_threshold=0.3, products=plain)
    with pytest.raises(ValueError, match="its source differs \\(another frame source object\\)"):
        MessageCache(SyntheticDataset(TINY), products=plain)
    served = MessageCache(world, products=plain)
    with pytest.raises(ValueError, match="must be a cache that computes its own products"):
        MessageCache(world, products=served)
    from hydra_env.config import make_config

    cfg = make_config("latent", dataset=TINY)
    assert serves_products(plain, cfg, world) and not serves_products(served, cfg, world)
    assert not serves_products(plain, cfg, SyntheticDataset(TINY))
    assert not serves_products(plain, make_config("latent", dataset=TINY, score_threshold=0.2), world)


def test_a_bench_job_casts_each_scan_once_across_its_caches(monkeypatch: pytest.MonkeyPatch) -> None:
    """late, heal and e2e: three caches (plain, HEAL's aligners, the E2E model); heal's and e2e's
    scans and other models' messages come from the plain one, and the records are those of the
    caches computing everything themselves."""
    job = Job("arch", 0.4, 0, 2, tuple(parse_policy(p) for p in ("late", "heal", "e2e")))
    envs = job_envs(job)
    late, heal, e2e = (e.messages for e in envs)
    assert len({id(late), id(heal), id(e2e)}) == 3
    assert late.products is None and heal.products is late and e2e.products is late
    stored = _counting(monkeypatch)
    shared = run_job(job)
    scans = [k for k in stored if k[0] == "scan"]
    assert scans and len(scans) == len(set(scans))  # every scan cast once in the job
    messages = [k for k in stored if k[0] == "message"]
    assert len(messages) == len(set(messages))
    import hydra_env.env.messages as messages_module

    monkeypatch.setattr(messages_module, "serves_products", lambda *a: False)
    stored.clear()
    alone = run_job(job)
    assert len([k for k in stored if k[0] == "scan"]) > len(scans)  # each cache cast its own
    for a, b in zip(shared, alone):
        assert a.policy == b.policy and len(a.steps) == len(b.steps) == 2
        for x, y in zip(a.steps, b.steps):
            for u, v in zip((*x.final, *x.gt), (*y.final, *y.gt)):
                assert np.array_equal(u, v)
            assert x.routes == y.routes and x.reward == y.reward and x.domain_scores == y.domain_scores


def test_a_store_fingerprint_names_its_device_and_cpu_stores_read_as_before(world: SyntheticDataset) -> None:
    from dataclasses import replace

    from hydra_env.env.message_store import MessageStoreError, StoreFingerprint

    cpu = MessageCache(world).fingerprint()
    assert cpu.device == "cpu" and "device" not in cpu.to_json()  # a CPU store's manifest is today's
    assert StoreFingerprint.from_json(cpu.to_json()) == cpu
    gpu = replace(cpu, device="cuda")
    assert gpu.to_json()["device"] == "cuda" and StoreFingerprint.from_json(gpu.to_json()) == gpu
    assert gpu.mismatch(cpu) == "device is 'cuda' in the store, '<absent>' in this env"
    with pytest.raises(MessageStoreError, match="fingerprint.device has the wrong type"):
        StoreFingerprint.from_json({**cpu.to_json(), "device": 0})


def test_bench_and_cache_build_take_a_device_and_refuse_an_unusable_one(capsys: pytest.CaptureFixture,
                                                                         tmp_path) -> None:  # noqa: ANN001
    from hydra_env.cli import main

    for argv in (["bench", "--device", "gpu"], ["cache", "build", "--out", "x", "--device", "cuda:x"]):
        with pytest.raises(SystemExit):
            main(argv)
        assert "--device must be cpu, cuda or cuda:N" in capsys.readouterr().err
    if not torch.cuda.is_available():
        out = tmp_path / "bench"
        assert main(["bench", "--device", "cuda", "--preset", "latent", "--policies", "late", "--worlds", "1",
                     "--frames", "1", "--out", str(out)]) == 2
        assert "sees no CUDA device" in capsys.readouterr().err and not out.exists()  # refused before any job
