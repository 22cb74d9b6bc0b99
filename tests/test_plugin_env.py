"""Plug-ins in the env and the bench (issue 33, item 3): an ``AgentSpec`` naming a detector plug-in,
``EnvConfig.fusion_operator`` naming the ego's stage-1 fusion, both checked at construction under the
trust rules, and the bench's ``--collaborators`` / ``--fusion`` axes (the plug-ins are
``tests/data/plugins/hydra_test_plugins.py``)."""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from hydra_env.config import AgentSpec, EnvConfig, make_config
from hydra_env.env.parallel_env import HydraParallelEnv
from hydra_env.env.pipeline import fuse_members
from hydra_env.perception.protocols import PluginError

MODULE = "hydra_test_plugins"
THIN = f"plugin:{MODULE}:Thin"
MAX_FUSION = f"{MODULE}:MaxFusion"


@pytest.fixture()
def plugins_on_path(monkeypatch: pytest.MonkeyPatch):  # noqa: ANN201
    monkeypatch.syspath_prepend(str(Path(__file__).parent / "data" / "plugins"))
    sys.modules.pop(MODULE, None)
    yield MODULE
    sys.modules.pop(MODULE, None)


def _config(kinds: tuple[str, ...] = ("pp-d0-s0", THIN, "pp-d1-s1"), **overrides) -> EnvConfig:  # noqa: ANN003
    cfg = make_config("latent", 0.0, **overrides)
    return replace(cfg, churn=replace(cfg.churn, initial=tuple(AgentSpec(m) for m in kinds)), episode_length=3)


def test_configs_name_plugins_by_syntax_only() -> None:
    assert AgentSpec("plugin:tiny-pp").model == "plugin:tiny-pp"
    assert AgentSpec("plugin:mypkg.models:make").model == "plugin:mypkg.models:make"
    for bad in ("plugin:", "plugin:a b", "plugin:../x", "tiny:pp"):
        with pytest.raises(ValueError, match=r"^AgentSpec.model must be a zoo model name .* or 'plugin:NAME'; got"):
            AgentSpec(bad)
    with pytest.raises(ValueError, match=r"^EnvConfig.fusion_operator must be None, an entry point name"):
        EnvConfig(fusion_operator="two words")
    with pytest.raises(ValueError, match=r"^EnvConfig.allow_modules must be a tuple"):
        EnvConfig(allow_modules=["mypkg"])
    with pytest.raises(ValueError, match=r"^EnvConfig.allow_modules: allow_modules entry 'my pkg' is not a dotted"):
        EnvConfig(allow_modules=("my pkg",))


def test_an_unallowed_plugin_is_refused_at_construction_and_never_imported(plugins_on_path: str) -> None:
    with pytest.raises(PluginError, match=rf"^detector plug-in '{MODULE}:Thin': module '{MODULE}' is not allowed "
                                          "and was not imported"):
        HydraParallelEnv(_config())
    with pytest.raises(PluginError, match=rf"^fusion operator plug-in '{MAX_FUSION}': module '{MODULE}' is not "
                                          "allowed"):
        HydraParallelEnv(_config(kinds=("pp-d0-s0",), fusion_operator=MAX_FUSION))
    with pytest.raises(PluginError, match=r"^detector plug-in 'not-installed' is neither an installed entry point"):
        HydraParallelEnv(_config(kinds=("plugin:not-installed",)))
    assert MODULE not in sys.modules


def test_a_plugin_that_breaks_its_protocol_is_refused_in_one_line(plugins_on_path: str) -> None:
    allow = (MODULE,)
    with pytest.raises(PluginError, match=rf"^detector plug-in '{MODULE}:Coarse': encode\(points\) returned a map of "
                                          r"shape \(32, 60, 60\), but its card declares \(channels, ny, nx\) = "
                                          r"\(32, 120, 120\)$"):
        HydraParallelEnv(_config(kinds=(f"plugin:{MODULE}:Coarse",), allow_modules=allow))
    with pytest.raises(PluginError, match=rf"^fusion operator plug-in '{MODULE}:NarrowFusion': fuses maps of "
                                          r"\(channels, ny, nx\) = \(32, 120, 120\)"):
        HydraParallelEnv(_config(kinds=("pp-d0-s0",), fusion_operator=f"{MODULE}:NarrowFusion", allow_modules=allow))
    with pytest.raises(ValueError, match=r"detector plug-in 'plugin:hydra_test_plugins:Thin' has no confidence\(map\)"):
        HydraParallelEnv(_config(allow_modules=allow, feature_codecs=("sparse",)))


def test_a_plugin_detector_is_a_collaborator_kind(plugins_on_path: str) -> None:
    from hydra_test_plugins import Thin  # the module is on the path and allowed below

    env = HydraParallelEnv(_config(allow_modules=(MODULE,)))
    _, infos = env.reset(seed=3)
    kinds = {infos[a]["truth"]["model"]: infos[a]["truth"]["kind"] for a in env.agents if a != "ego"}
    assert kinds == {"pp-d0-s0": "H_P", THIN: "X_P", "pp-d1-s1": "X_P"}
    cache = env.messages
    info = cache.model_info(THIN)
    assert (info.name, info.feature_channels, info.feature_grid) == (THIN, 32, cache.ego_info.feature_grid)
    msg = cache.message(0, 0, 1, THIN, "d0")
    independent = Thin()
    points = cache.points(0, 0, 1, "d0")
    assert torch.equal(msg.features, independent.encode(points))
    boxes = independent.decode(msg.features, cache.score_threshold)
    assert np.array_equal(msg.detections.boxes, boxes.boxes) and np.array_equal(msg.detections.scores, boxes.scores)
    assert msg.info is info
    adapted = cache.adapted(0, 0, 1, THIN, "d0")  # 32 channels padded to the ego's 64 (naive adapt)
    assert adapted.shape == (64, 120, 120) and torch.equal(adapted[:32], msg.features) and not adapted[32:].any()
    for _ in range(3):
        _, rewards, *_ = env.step({a: np.zeros(2, dtype=np.int64) if a == "ego" else 2 for a in env.agents})
        assert 0.0 <= rewards["ego"] <= 1.0


def test_a_fusion_operator_plugin_runs_stage_one(plugins_on_path: str) -> None:
    from hydra_test_plugins import MaxFusion

    kinds = ("pp-d0-s0", "pp-d1-s1")
    plugged = HydraParallelEnv(_config(kinds, fusion_operator=MAX_FUSION, allow_modules=(MODULE,)))
    shipped = HydraParallelEnv(_config(kinds))
    cache = plugged.messages
    assert type(cache.fuser).__name__ == "MaxFusion" and shipped.messages.fuser is shipped.messages.collaborative
    assert cache.settings["fusion_operator"] == MAX_FUSION and "fusion_operator" not in shipped.messages.settings
    members = [(1, "pp-d0-s0", "d0"), (2, "pp-d1-s1", "d1")]
    poses = np.array([[5.0, -2.0, 0.1], [-12.0, 4.0, -0.2]])
    got = fuse_members(cache, 0, 0, "d0", members, poses)
    maps = [cache.adapted(0, 0, a, m, d) for a, m, d in members]
    want = MaxFusion().fuse(cache.ego_message(0, 0, "d0").features, maps, poses, cache.score_threshold)
    assert np.array_equal(got.boxes, want.boxes) and np.array_equal(got.scores, want.scores)
    theirs = fuse_members(shipped.messages, 0, 0, "d0", members, poses)
    assert len(theirs.boxes) != len(got.boxes) or not np.allclose(theirs.scores, got.scores)
    calls = cache.fuser.calls
    plugged.reset(seed=1)
    plugged.step({a: np.zeros(2, dtype=np.int64) if a == "ego" else 2 for a in plugged.agents})
    assert cache.fuser.calls == calls + 1  # stage 1 of the step went through the plug-in


def test_store_members_leave_plugin_detectors_out() -> None:
    from hydra_env.env.store_build import store_members

    assert store_members(_config()) == (("pp-d0-s0", "d0"), ("pp-d1-s1", "d1"))


def test_bench_axes_tag_jobs_and_allow_modules_only_where_named() -> None:
    from hydra_env.bench.experiments import build_jobs
    from hydra_env.bench.sweep import grid_jobs

    kinds = ("pp-d0-s0", THIN, "pp-d1-s1")
    jobs = build_jobs(["latent", "homogeneous"], ["hydra"], [0.0], 1, 2, fusion=("default", MAX_FUSION),
                      collaborators=kinds, allow_modules=(MODULE,))
    assert len(jobs) == grid_jobs(["latent", "homogeneous"], [0.0], 1, 1, [2], 8, fusion=("default", MAX_FUSION)) == 8
    latent = [j for j in jobs if j.tag.startswith("kinds=")]
    assert [j.tag for j in latent] == [f"kinds={','.join(kinds)} fusion=default", f"kinds={','.join(kinds)} fusion={MAX_FUSION}"]
    for j in latent:
        o = dict(j.overrides)
        assert tuple(s.model for s in o["churn"].initial) == kinds and o["allow_modules"] == (MODULE,)
    homogeneous = [j for j in jobs if j.tag.startswith("k=")]  # their own H_P agents, a grid value of fusion each
    plain = [j for j in homogeneous if j.tag.endswith("fusion=default")]
    assert len(plain) == 3 and all("allow_modules" not in dict(j.overrides) for j in plain)
    assert all(dict(j.overrides)["fusion_operator"] is None for j in plain)
    crowd = build_jobs(["latent"], ["hydra"], [0.0], 1, 2, collaborators=("pp-d0-s0",) * 20)[0]
    assert dict(crowd.overrides)["max_agents"] == 20  # the id pool holds every initial agent
    assert "max_agents" not in dict(latent[0].overrides)
    with pytest.raises(ValueError, match=r"collaborators = .*: they replace the collaborators of the presets"):
        build_jobs(["churn"], ["hydra"], [0.0], 1, 2, collaborators=kinds)
    with pytest.raises(ValueError, match=r"^fusion = 'a b': each value must be 'default'"):
        build_jobs(["latent"], ["hydra"], [0.0], 1, 2, fusion=("a b",))
    with pytest.raises(ValueError, match=r"^collaborators = 'plugin:': each value must be a zoo model name"):
        build_jobs(["latent"], ["hydra"], [0.0], 1, 2, collaborators=("plugin:",))


def test_sweep_files_take_the_plugin_axes(tmp_path: Path) -> None:
    from hydra_env.bench.sweep import SweepError, load_sweep

    path = tmp_path / "s.toml"
    path.write_text('presets = ["latent"]\npolicies = ["hydra"]\nnoises = [0.0]\nfusion = ["default", "mpda"]\n'
                    'collaborators = ["plugin:tiny-pp", "pp-d1-s1", "pp-d1-s1"]\n')
    sweep = load_sweep(path)
    assert sweep.fusion == ("default", "mpda") and sweep.collaborators == ("plugin:tiny-pp", "pp-d1-s1", "pp-d1-s1")
    path.write_text('presets = ["churn"]\npolicies = ["hydra"]\nnoises = [0.0]\ncollaborators = ["pp-d1-s1"]\n')
    with pytest.raises(SweepError, match=r"s.toml: collaborators = \['pp-d1-s1'\]: they replace"):
        load_sweep(path)
    path.write_text('presets = ["latent"]\npolicies = ["hydra"]\nnoises = [0.0]\nfusion = ["x", "x"]\n')
    with pytest.raises(SweepError, match=r"fusion = \['x', 'x'\]: duplicate values"):
        load_sweep(path)


def test_bench_plays_plugins_from_the_command_line(plugins_on_path: str, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from hydra_env.cli import main

    kinds = f"pp-d0-s0,{THIN},pp-d1-s1"
    assert main(["bench", "--preset", "latent", "--policies", "intermediate", "late", "--noise", "0", "--frames", "2",
                 "--worlds", "1", "--first-world", "7001", "--workers", "1", "--bootstrap", "20", "--quiet",
                 "--collaborators", kinds, "--fusion", f"default,{MAX_FUSION}", "--allow-module", MODULE,
                 "--out", str(tmp_path / "o")]) == 0
    printed = capsys.readouterr().out
    assert f"plug-in fusion operator '{MAX_FUSION}': {MAX_FUSION}" in printed
    assert f"plug-in detector '{MODULE}:Thin': {MODULE}:Thin" in printed
    rows = json.loads((tmp_path / "o" / "results.json").read_text())["per_world"]
    ap = {(r["tag"], r["policy"]): r["ap@0.5"] for r in rows}
    default, plugged = f"kinds={kinds} fusion=default", f"kinds={kinds} fusion={MAX_FUSION}"
    assert set(ap) == {(t, p) for t in (default, plugged) for p in ("intermediate", "late")}
    assert ap[(default, "late")] == ap[(plugged, "late")]  # late fusion runs no stage 1 with members
    assert ap[(default, "intermediate")] != ap[(plugged, "intermediate")]


def test_the_zoo_command_lists_installed_plugins_without_importing_them(monkeypatch: pytest.MonkeyPatch) -> None:
    from importlib.metadata import EntryPoint

    import hydra_env.core.plugins as core_plugins
    from hydra_env.cli.zoo import plugin_listing

    monkeypatch.setattr(core_plugins, "entry_points", lambda group: [])
    assert plugin_listing() == ["\nplug-ins: none installed (docs/plugins.md: entry points of hydra_env.detectors, "
                                "hydra_env.fusion, hydra_env.policies)"]
    eps = [EntryPoint("mine", "never_imported_pkg.models:make", "hydra_env.detectors"),
           EntryPoint("mpda", "never_imported_pkg.fusion:MPDA", "hydra_env.fusion"),
           EntryPoint("router", "never_imported_pkg.router:Router", "hydra_env.policies")]
    monkeypatch.setattr(core_plugins, "entry_points", lambda group: [e for e in eps if e.group == group])
    lines = plugin_listing()
    assert [ln.split()[:3] for ln in lines[1:]] == [
        ["plugin:mine", "hydra_env.detectors", "never_imported_pkg.models:make"],
        ["mpda", "hydra_env.fusion", "never_imported_pkg.fusion:MPDA"],
        ["router", "hydra_env.policies", "never_imported_pkg.router:Router"]]
    assert "never_imported_pkg" not in sys.modules
