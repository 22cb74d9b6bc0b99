"""The message store (``hydra-env cache build``, ``EnvConfig.message_store``): the same episodes with and
without it, a partial store falling back, refusals (other settings, tampered or truncated files), atomic
builds, the CLI, and maps handed out as views of the memory map."""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import digest

from hydra_env.cli import main
from hydra_env.config import PRESETS, EnvConfig, make_config
from hydra_env.data import DatasetConfig, SyntheticDataset
from hydra_env.data.storage.atomic import TMP_TAG, sibling_glob
from hydra_env.env.message_store import MessageStore, MessageStoreError, MessageStoreMismatch, group_dir
from hydra_env.env.messages import MessageCache
from hydra_env.env.parallel_env import HydraParallelEnv
from hydra_env.env.store_build import build_message_store, plan_message_store
from policies.hydra import HyDRA

DATA = DatasetConfig(seed=5, num_sequences=1, num_frames=3, domains=("d0", "d1", "d2"))


def _config(preset: str = "latent", store: Path | None = None, **overrides) -> EnvConfig:  # noqa: ANN003
    return make_config(preset, 0.4, dataset=DATA, message_store=None if store is None else str(store), **overrides)


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Every row latent's agents can send, of all 3 frames."""
    return build_message_store(tmp_path_factory.mktemp("ms") / "latent", _config(), progress=False)


@pytest.fixture(scope="module")
def partial(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Only the ego's own row of frame 0 (small: the tamper tests copy it)."""
    return build_message_store(tmp_path_factory.mktemp("ms") / "ego0", _config(), members=(), frames=1, progress=False)


def _episode(config: EnvConfig, casts: list[int] | None = None) -> tuple[list[str], HydraParallelEnv]:
    """Digests of reset's and every step's outputs of one HyDRA episode (obs, rewards, flags, infos)."""
    env = HydraParallelEnv(config)
    if casts is not None:
        scan = env.source.scan

        def counted(*a):  # noqa: ANN002, ANN202
            casts.append(1)
            return scan(*a)

        env.source.scan = counted  # type: ignore[method-assign]
    policy = HyDRA()
    obs, infos = env.reset(seed=1)
    policy.reset(env)
    out = [digest(obs, infos)]
    while env.agents:
        actions = policy.act({a: obs[a] for a in env.agents}, {a: infos[a] for a in env.agents})
        obs, rewards, terms, truncs, infos = env.step(actions)
        out.append(digest(obs, rewards, terms, truncs, infos))
    return out, env


def test_latent_episode_is_identical_with_the_store_and_casts_no_scan(store: Path) -> None:
    cold, _ = _episode(_config())
    casts: list[int] = []
    warm, env = _episode(_config(store=store), casts)
    assert warm == cold
    assert casts == []  # every product came from the store: no LiDAR, no detector
    assert env.messages.store.stats.misses == {}
    assert env.messages.store.stats.hits["message"] > 0 and env.messages.store.stats.hits["local"] > 0


def test_churn_episode_is_identical_with_the_store(store: Path) -> None:
    cold, _ = _episode(_config("churn"))
    warm, env = _episode(_config("churn", store))
    assert warm == cold and env.messages.store.stats.hits["hits"] > 0


def test_a_partial_store_falls_back_and_counts_its_misses(partial: Path) -> None:
    cold, _ = _episode(_config())
    warm, env = _episode(_config(store=partial))
    assert warm == cold
    stats = env.messages.store.stats
    assert stats.hits["message"] >= 1 and stats.misses["message"] > 0 and stats.misses["local"] > 0


def test_every_product_is_the_computed_one_and_maps_are_views_of_the_map(store: Path) -> None:
    source = SyntheticDataset(DATA)
    plain, stored = MessageCache(source), MessageCache(source, store=str(store))
    group = stored.store._groups[("pp-d1-s1", "d1")]  # noqa: SLF001 - the mapped file itself
    (s, t, a), = [k for k, i in group.rows.items() if i == 1]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # torch warns on a read-only array: the mapping is copy-on-write
        msg = stored.message(s, t, a, "pp-d1-s1", "d1")
    ref = plain.message(s, t, a, "pp-d1-s1", "d1")
    assert msg.features.dtype == ref.features.dtype and torch.equal(msg.features, ref.features)
    assert np.shares_memory(msg.features.numpy(), group.features.array)
    for got, want in ((msg.detections, ref.detections), (stored.local_decoding(s, t, a, "pp-d1-s1", "d1"),
                                                          plain.local_decoding(s, t, a, "pp-d1-s1", "d1"))):
        for f in ("boxes", "scores", "labels"):
            assert getattr(got, f).dtype == getattr(want, f).dtype
            np.testing.assert_array_equal(getattr(got, f), getattr(want, f))
    np.testing.assert_array_equal(stored.confidence(s, t, a, "pp-d1-s1", "d1"), plain.confidence(s, t, a, "pp-d1-s1", "d1"))
    np.testing.assert_array_equal(stored.hit_counts(s, t, a, "d1"), plain.hit_counts(s, t, a, "d1"))
    assert msg.info == ref.info
    assert stored.cache.stats.by_kind.get("message", 0) == 0  # served by the store, not computed into the LRU


@pytest.mark.parametrize(("overrides", "field"), [
    ({"score_threshold": 0.2}, "fingerprint.score_threshold"),
    ({"dataset": DatasetConfig(seed=6, num_sequences=1, num_frames=3, domains=("d0", "d1", "d2"))},
     "fingerprint.source.dataset.seed"),
])
def test_a_store_of_other_settings_is_refused_naming_the_field(store: Path, overrides: dict, field: str) -> None:
    config = make_config("latent", 0.0, **{"dataset": DATA, **overrides}, message_store=str(store))
    with pytest.raises(MessageStoreMismatch, match=field.replace(".", r"\.")):
        HydraParallelEnv(config)


def test_other_weights_and_unfingerprinted_sources_are_refused(partial: Path, tmp_path: Path) -> None:
    copy = tmp_path / "s"
    shutil.copytree(partial, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["groups"][0]["model_sha256"] = "0" * 64  # as if built with other weights of pp-d0-s0
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(MessageStoreMismatch, match=r"groups\[pp-d0-s0@d0\]\.model_sha256"):
        MessageCache(SyntheticDataset(DATA), store=str(copy))

    class Recorded(SyntheticDataset):  # any source but the generated world itself has no fingerprint
        pass

    with pytest.raises(MessageStoreError, match="only with the generated world"):
        MessageCache(Recorded(DATA), store=str(partial))


def test_tampered_and_truncated_files_are_refused_naming_them(partial: Path, tmp_path: Path) -> None:
    base = group_dir("pp-d0-s0", "d0")
    copy = tmp_path / "flip"
    shutil.copytree(partial, copy)
    with open(copy / base / "features.npy", "r+b") as f:  # one bit of the map's data
        f.seek(-10, 2)
        byte = f.read(1)
        f.seek(-10, 2)
        f.write(bytes([byte[0] ^ 1]))
    cache = MessageCache(SyntheticDataset(DATA), store=str(copy))  # opening maps, it does not hash the maps
    with pytest.raises(MessageStoreError, match=r"features\.npy row 0 .* does not match its sha256"):
        cache.message(0, 0, 0, "pp-d0-s0", "d0")
    with pytest.raises(MessageStoreError, match=r"features\.npy does not match its sha256"):
        MessageStore(copy).verify()

    copy = tmp_path / "boxes"
    shutil.copytree(partial, copy)
    data = bytearray((copy / base / "boxes.npy").read_bytes())
    data[-1] ^= 1
    (copy / base / "boxes.npy").write_bytes(bytes(data))
    with pytest.raises(MessageStoreError, match=r"boxes\.npy does not match its sha256"):
        MessageStore(copy)

    copy = tmp_path / "short"
    shutil.copytree(partial, copy)
    with open(copy / base / "features.npy", "r+b") as f:
        f.truncate(1000)
    with pytest.raises(MessageStoreError, match=r"features\.npy is truncated"):
        MessageStore(copy)


def test_a_failed_build_leaves_no_store_and_keeps_the_old_one(partial: Path, tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*a, **k):  # noqa: ANN002, ANN003, ANN202
        raise RuntimeError("killed mid-build")

    out = tmp_path / "store"
    monkeypatch.setattr(MessageCache, "local_decoding", broken)
    with pytest.raises(RuntimeError, match="killed mid-build"):
        build_message_store(out, _config(), members=(), frames=1, progress=False)
    assert not out.exists() and sibling_glob(out, TMP_TAG) == []
    monkeypatch.undo()

    shutil.copytree(partial, out)
    before = (out / "manifest.json").read_bytes()
    monkeypatch.setattr(MessageCache, "local_decoding", broken)
    with pytest.raises(RuntimeError):
        build_message_store(out, _config(), members=(), frames=1, progress=False, overwrite=True)
    monkeypatch.undo()
    assert (out / "manifest.json").read_bytes() == before and MessageStore(out).verify() > 0
    (tmp_path / f".store{TMP_TAG}123-abcdefabcdef").mkdir()  # what a SIGKILLed build leaves
    with pytest.raises(MessageStoreError, match="already holds a message store"):
        build_message_store(out, _config(), members=(), frames=1, progress=False)
    build_message_store(out, _config(), members=(), frames=1, progress=False, overwrite=True)
    assert sibling_glob(out, TMP_TAG) == [] and MessageStore(out).verify() > 0


def test_cli_build_info_verify(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    args = ["cache", "build", "--out", str(out), "--seed", "5", "--sequences", "1", "--frames", "3",
            "--first-frames", "1", "--model", "pp-d1-s1", "--no-confidence", "--quiet"]
    assert main([*args, "--dry-run"]) == 0 and not out.exists()
    printed = capsys.readouterr().out
    assert "pp-d1-s1@d1" in printed and "on disk" in printed
    assert main(args) == 0
    assert main(["cache", "info", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "pp-d1-s1@d1" in printed and "seed 5" in printed and "1 frames" in printed
    assert main(["cache", "verify", str(out), "--quiet"]) == 0 and "ok:" in capsys.readouterr().out
    with open(out / group_dir("pp-d1-s1", "d1") / "features.npy", "r+b") as f:
        f.seek(-1, 2)
        f.write(b"\x7f")
    assert main(["cache", "verify", str(out), "--quiet"]) == 2
    assert "does not match its sha256" in capsys.readouterr().err
    # the store serves an env of the same world: the plan's rows are those it holds
    plan = plan_message_store(_config(), members=(("pp-d1-s1", "d1"),), frames=1)
    assert {g.model for g in plan.groups} == {"pp-d0-s0", "pp-d1-s1"}


def test_cli_defaults_are_the_configs() -> None:
    from hydra_env.cli import cache

    assert cache.PRESET_NAMES == tuple(sorted(PRESETS))
    assert cache.DEFAULTS == {k: getattr(EnvConfig(), k) for k in cache.DEFAULTS}
