"""Every script in examples/ runs on a tiny setting (imported and called like the command line)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load(name: str):  # noqa: ANN202
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_random_rollout(capsys: pytest.CaptureFixture[str]) -> None:
    mean = _load("random_rollout").main(["--preset", "churn", "--frames", "3", "--pose-noise", "0.4"])
    out = capsys.readouterr().out
    assert 0.0 <= mean <= 1.0 and out.count("AP@0.5") == 3 and "mean per-step reward" in out


def test_sb3_router(capsys: pytest.CaptureFixture[str]) -> None:
    random_reward, ppo_reward = _load("sb3_router").main(["--steps", "128", "--frames", "3"])
    assert 0.0 <= random_reward <= 1.0 and 0.0 <= ppo_reward <= 1.0
    assert "PPO after 128 steps" in capsys.readouterr().out


@pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested")
def test_torchrl_fixed_slots() -> None:
    pytest.importorskip("torchrl")
    rollout = _load("torchrl_fixed_slots").main(["--steps", "3", "--slots", "2"])
    assert rollout.batch_size == (3,) and rollout["slot", "action"].shape == (3, 2)
