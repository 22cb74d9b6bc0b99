"""Sweep files: the shipped experiments, the grid they expand to, and one clear line per defect."""

from __future__ import annotations

from pathlib import Path

import pytest

from hydra_env.bench.experiments import EXPERIMENTS, SWEEPS_DIR, build_jobs, sweep_jobs
from hydra_env.bench.sweep import ChurnSetting, Sweep, SweepError, load_sweep, parse_sweep

MAIN = ("no_fusion", "late", "intermediate", "metadata", "coalign", "hydra_coalign", "hydra")
THRESHOLD = (tuple(f"hydra(tau={t}, alignment=0)" for t in (0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5))
             + tuple(f"hydra(sigma={s}, alignment=0)" for s in (0.02, 0.05, 0.2, 0.5)))
OLD_EXPERIMENTS = {  # the definitions experiments.py held in code before they became sweep files
    "main": (("arch", "latent"), MAIN + ("heal", "hydra_heal", "e2e"), (0.0, 0.4), 5, 1, 20),
    "noise": (("latent",), ("no_fusion", "late", "intermediate", "coalign", "hydra"), (0.0, 0.2, 0.4, 0.6), 5, 1, 20),
    "ablation": (("arch",), ("late", "late_agpgo", "intermediate", "intermediate_agpgo", "hydra_noalign", "hydra"),
                 (0.4,), 5, 1, 20),
    "scalability": (("scalability",), ("late", "hydra"), (0.0,), 5, 1, 15),
    "threshold": (("latent", "arch"), THRESHOLD, (0.0,), 5, 1, 15),
    "churn": (("churn",), MAIN, (0.0, 0.4), 5, 1, 30),
    "fusion": (("homogeneous",), ("no_fusion", "late", "intermediate"), (0.0, 0.4), 5, 3, 20),
    "router": (("latent", "arch", "churn", "heldout"), ("no_fusion", "late", "intermediate", "coalign", "hydra",
                                                       "learned"), (0.0, 0.4), 5, 1, 20),
}


def test_shipped_sweeps_are_the_built_in_experiments() -> None:
    assert list(EXPERIMENTS) == [*OLD_EXPERIMENTS, "comm", "attack"]  # later: test_bench_comm.py, test_defenses.py
    for name, (presets, policies, noises, worlds, seeds, frames) in OLD_EXPERIMENTS.items():
        exp = EXPERIMENTS[name]
        assert (exp.name, exp.presets, exp.policies, exp.noises, exp.worlds, exp.seeds, exp.frames) == \
               (name, presets, policies, noises, worlds, seeds, (frames,)), name
        assert (exp.first_world, exp.max_collaborators, exp.churn, exp.links, exp.allow_modules) == (4242, 8, (), (), ())
        assert exp == load_sweep(SWEEPS_DIR / f"{name}.toml")
    main = EXPERIMENTS["main"]
    assert sweep_jobs(main) == build_jobs(main.presets, main.policies, main.noises, 1, 20, worlds=5)
    assert len(sweep_jobs(EXPERIMENTS["scalability"])) == 5 * 8


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "sweep.toml"
    path.write_text(text)
    return path


def test_sweep_grid_with_frames_and_churn_settings(tmp_path: Path) -> None:
    path = _write(tmp_path, """
name = "study"
presets = ["latent", "churn"]
policies = ["late", "hydra(tau=0.2)"]
noises = [0, 0.4]
worlds = 2
seeds = 1
frames = [3, 5]

[[churn]]
name = "fast"
arrival_rate = 0.6
mean_lifetime = 4.0

[[churn]]
name = "stay"
mean_lifetime = "none"
mix = ["pp-d0-s0", "pp-d1-s1"]
""")
    sweep = load_sweep(path)
    assert sweep.noises == (0.0, 0.4) and sweep.frames == (3, 5) and sweep.worlds == 2
    assert sweep.churn == (ChurnSetting("fast", (("arrival_rate", 0.6), ("mean_lifetime", 4.0))),
                           ChurnSetting("stay", (("mean_lifetime", None), ("mix", ("pp-d0-s0", "pp-d1-s1")))))
    jobs = sweep_jobs(sweep)
    # latent: 2 noises x 2 worlds x 2 frames; churn: the same x 2 churn settings
    assert len(jobs) == 8 + 16
    assert {j.tag for j in jobs if j.preset == "latent"} == {"frames=3", "frames=5"}
    churn = [j for j in jobs if j.preset == "churn"]
    assert {j.tag for j in churn} == {"churn=fast frames=3", "churn=fast frames=5", "churn=stay frames=3",
                                      "churn=stay frames=5"}
    fast = next(j for j in churn if j.tag == "churn=fast frames=5" and j.noise == 0.4)
    cfg = dict(fast.overrides)["churn"]
    assert (cfg.arrival_rate, cfg.mean_lifetime, cfg.pose_noise.pos_std, fast.frames) == (0.6, 4.0, 0.4, 5)
    stay = dict(next(j for j in churn if j.tag.startswith("churn=stay")).overrides)["churn"]
    assert stay.mean_lifetime is None and [a.model for a in stay.mix] == ["pp-d0-s0", "pp-d1-s1"]
    assert stay.arrival_rate == 0.3  # the churn preset's, unchanged


def test_minimal_sweep_takes_the_defaults() -> None:
    s = parse_sweep({"presets": ["latent"], "policies": ["late"], "noises": [0.4]}, "mine.toml", "mine")
    assert s == Sweep("mine", ("latent",), ("late",), (0.4,), 5, 1, (20,))


BASE = 'presets = ["latent"]\npolicies = ["late"]\nnoises = [0.0]\n'


@pytest.mark.parametrize(("text", "expected"), [
    ('presets = ["latent"]\npolicies = ["late", "nope"]\nnoises = [0.0]\n', "policies: unknown policy 'nope'"),
    ('presets = ["latent"]\npolicies = ["late"]\nnoises = [0.0, -0.4]\n', "noises = -0.4: a pose noise must be a number in [0, 100]"),
    ('presets = ["latent"]\npolicies = ["late"]\nnoises = ["0.4"]\n', "noises = '0.4': a pose noise must be a number"),
    ('presets = ["latent"]\npolicies = ["late"]\nnoises = []\n', "noises is empty: the grid would have no jobs"),
    ('presets = []\npolicies = ["late"]\nnoises = [0.0]\n', "presets is empty: the grid would have no jobs"),
    ('presets = ["latent"]\npolicies = []\nnoises = [0.0]\n', "policies is empty"),
    (BASE + "frames = []\n", "frames is empty"),
    (BASE + "nosies = [0.2]\n", "unknown key 'nosies'; allowed: name, presets, policies, noises"),
    ('presets = ["latent"]\npolicies = ["late"]\n', "missing key 'noises'"),
    ('presets = ["latnt"]\npolicies = ["late"]\nnoises = [0.0]\n', "presets = 'latnt': unknown; allowed: arch, attack, churn"),
    (BASE + "frames = 0\n", "frames = 0: must be an integer >= 1"),
    (BASE + "worlds = 2.5\n", "worlds = 2.5: must be an integer >= 1"),
    (BASE + "first_world = 8100\nworlds = 3\n", "would play dataset seed 8101"),
    (BASE + "[[churn]]\nname = 'x'\n", "churn settings apply to the 'churn' preset"),
    ('presets = ["churn"]\npolicies = ["late"]\nnoises = [0.0]\n[[churn]]\nname = "x"\narrival_rate = -1\n',
     "churn setting 'x': "),
    ('presets = ["churn"]\npolicies = ["late"]\nnoises = [0.0]\n[[churn]]\nname = "x"\nspeed = 1\n',
     "churn.speed = 1: unknown key; allowed: name, arrival_rate"),
    ('presets = ["latent"]\npolicies = ["late", "late"]\nnoises = [0.0]\n', "duplicate values ['late']"),
    ('presets = ["latent"\n', "not valid TOML"),
])
def test_sweep_errors_are_one_clear_line(tmp_path: Path, text: str, expected: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(SweepError) as exc:
        load_sweep(path)
    message = str(exc.value)
    assert expected in message and message.startswith(str(path)) and "\n" not in message, message


def test_cli_reports_a_bad_sweep_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from hydra_env.cli import main

    path = _write(tmp_path, 'presets = ["latent"]\npolicies = ["hydra", "nope"]\nnoises = [0.0]\n')
    assert main(["bench", "--quiet", "--sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith(f"hydra-env bench: error: {path}: policies: unknown policy 'nope'")
    assert not (tmp_path / "out").exists()
    assert main(["bench", "--quiet", "--sweep", str(tmp_path / "missing.toml")]) == 2
    assert "cannot read the sweep file" in capsys.readouterr().err
