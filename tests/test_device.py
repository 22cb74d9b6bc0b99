"""EnvConfig.device: validated, resolved at construction, CUDA refused clearly where torch has none; the
CPU path unchanged (the seeded digests guard that bit for bit)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hydra_env.config import EnvConfig, make_config
from hydra_env.data import DatasetConfig
from hydra_env.env.factory import make_parallel_env
from hydra_env.perception import zoo
from hydra_env.perception.device import check_on_device, resolve_device

TINY = DatasetConfig(seed=3, num_sequences=1, num_frames=2, domains=("d0", "d1", "d2"))
NO_CUDA = not torch.cuda.is_available()


@pytest.mark.parametrize("bad", ["gpu", "cuda:", "cuda:x", "CPU", "", "cuda:1234", 0, None, "mps"])
def test_malformed_devices_are_refused_by_the_config(bad: object) -> None:
    with pytest.raises(ValueError, match="device"):
        EnvConfig(device=bad)  # type: ignore[arg-type]


@pytest.mark.skipif(not NO_CUDA, reason="a CUDA device is available")
@pytest.mark.parametrize("spec", ["cuda", "cuda:0", "cuda:3"])
def test_cuda_without_a_gpu_fails_at_construction_with_a_clear_error(spec: str) -> None:
    with pytest.raises(ValueError, match=rf"EnvConfig.device '{spec}': torch .* sees no CUDA device.*use device='cpu'"):
        make_parallel_env("latent", dataset=TINY, device=spec)


def test_cpu_only_models_are_refused_on_another_device() -> None:
    check_on_device("pointpillars", "pp-d0-s0", torch.device("cuda"))  # fine
    check_on_device("second", "second-d0-s3", torch.device("cpu"))  # fine
    with pytest.raises(ValueError, match="second-d0-s3.*CPU only"):
        check_on_device("second", "second-d0-s3", torch.device("cuda:0"))
    assert resolve_device("cpu") == torch.device("cpu")


def test_the_cpu_device_gives_the_default_episode() -> None:
    """device='cpu' spelled out is the default: the same observations and rewards."""
    runs = []
    for kw in ({}, {"device": "cpu"}):
        env = make_parallel_env("latent", dataset=TINY, **kw)
        obs, _ = env.reset(seed=1)
        _, rewards, *_ = env.step({a: (np.array([2, 0]) if a == "ego" else 2) for a in env.agents})
        runs.append((obs["ego"]["detections"].copy(), rewards["ego"]))
        assert str(env.messages.device) == "cpu"
    assert np.array_equal(runs[0][0], runs[1][0]) and runs[0][1] == runs[1][1]


def test_models_follow_the_device_they_are_moved_to() -> None:
    """Detector.device reports where the weights are, and encode / decode accept CPU inputs there."""
    det = zoo.load("pp-d0-s0")
    assert det.device == torch.device("cpu")
    points = np.random.default_rng(0).uniform(-40, 40, size=(500, 4)).astype(np.float32)
    points[:, 2], points[:, 3] = -1.0, 0.5
    features = det.encode(points)
    assert features.device == det.device and det.decode(features).boxes.shape[1:] == (7,)
    assert make_config("latent", device="cpu").device == "cpu"
