"""The example plug-in package: its factories meet hydra-env's protocols, its weights are verified on
read, and MPDA keeps its invariants (a collaborator that covers no ego cell changes nothing).

Run where the package is importable (``pip install -e examples/hydra_plugins_example``); skipped
otherwise. About 10 s on 2 cores.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("hydra_plugins_example")

from hydra_env.perception import zoo  # noqa: E402
from hydra_env.perception.protocols import check_detector, check_fusion_operator, probe_cloud  # noqa: E402

from hydra_plugins_example.detector import NAME as DETECTOR_NAME  # noqa: E402
from hydra_plugins_example.detector import build_tiny_pp, make_detector  # noqa: E402
from hydra_plugins_example.mpda import EGO, MPDA, grad_reverse, make_mpda  # noqa: E402
from hydra_plugins_example.weights import WEIGHTS_DIR, WeightsError, load_weights, sha256_hex  # noqa: E402


@pytest.fixture(scope="module")
def detector():  # noqa: ANN201
    torch.set_num_threads(1)
    return make_detector(device="cpu")


@pytest.fixture(scope="module")
def mpda() -> MPDA:
    torch.set_num_threads(1)
    return make_mpda(device="cpu")


@pytest.fixture(scope="module")
def ego_map() -> torch.Tensor:
    """A real map of the ego's encoder (the probe cloud), not noise."""
    return zoo.load(EGO).encode(probe_cloud(seed=3, n=6000))


def test_the_detector_factory_meets_the_protocol(detector) -> None:  # noqa: ANN001
    info = check_detector(detector, DETECTOR_NAME, device="cpu")
    assert (info.name, info.arch, info.domain) == ("tiny-pp", "pointpillars", "d0")
    assert (info.feature_channels, info.feature_grid.ny, info.feature_grid.nx, info.feature_grid.cell) == (32, 96, 96, 1.0)
    assert info.voxel_size == (0.5, 0.5, 6.0) and not detector.training
    assert info.feature_grid != zoo.load(EGO).info.feature_grid  # another grid than the zoo's: heterogeneous
    features = detector.encode(probe_cloud())
    conf = detector.confidence(features)
    assert conf.shape == (96, 96) and conf.dtype == np.float32 and 0.0 <= conf.min() <= conf.max() <= 1.0
    assert sum(p.numel() for p in detector.parameters()) < 200_000


def test_the_mpda_factory_meets_the_fusion_protocol_on_the_egos_card(mpda: MPDA) -> None:
    ego_info = zoo.load(EGO).info
    assert check_fusion_operator(mpda, "mpda", ego=ego_info, device="cpu") == ego_info
    assert not mpda.training and not any(p.requires_grad for p in mpda.ego.parameters())
    assert sum(p.numel() for p in mpda.trainable().parameters()) < 100_000


def test_mpda_with_a_collaborator_outside_the_grid_is_the_egos_shipped_path_alone(mpda: MPDA,
                                                                                 ego_map: torch.Tensor) -> None:
    shipped = zoo.load_collaborative(EGO)
    alone = mpda.fuse(ego_map, [], np.zeros((0, 3)))
    reference = shipped.fuse(ego_map, [], np.zeros((0, 3)))
    far = mpda.fuse(ego_map, [ego_map.clone()], np.array([[500.0, -300.0, 0.7]]))
    assert len(alone) > 0
    for d in (alone, far):
        np.testing.assert_array_equal(d.boxes, reference.boxes)
        np.testing.assert_array_equal(d.scores, reference.scores)
        np.testing.assert_array_equal(d.labels, reference.labels)
    fused, _ = mpda.fused_maps([torch.stack([ego_map, ego_map])], [np.array([[500.0, -300.0, 0.7]])])
    assert torch.equal(fused[0], ego_map)  # bit for bit


def test_mpda_changes_exactly_the_cells_a_collaborator_covers(mpda: MPDA, ego_map: torch.Tensor) -> None:
    other = zoo.load("pp-d1-s1").encode(probe_cloud(seed=4, n=6000))
    with torch.no_grad():
        fused, resized = mpda.fused_maps([torch.stack([ego_map, other])], [np.array([[60.0, 0.0, 0.0]])])
    xs, _ = mpda.info.feature_grid.cell_centers()
    uncovered = torch.from_numpy(xs < 60.0 - 48.0)  # ego columns the sender's range (x >= 12 m) does not reach
    assert torch.equal(fused[0][:, :, uncovered], ego_map[:, :, uncovered])
    assert (fused[0][:, :, ~uncovered] - ego_map[:, :, ~uncovered]).abs().max() > 1e-3  # the trained fusion acts
    assert bool((fused >= 0).all()) and resized[0].shape == (1, *other.shape)


def test_the_gradient_reversal_layer_and_the_training_path(mpda: MPDA, ego_map: torch.Tensor) -> None:
    x = torch.ones(3, requires_grad=True)
    grad_reverse(x, 0.25).sum().backward()
    assert torch.equal(x.grad, torch.full((3,), -0.25))
    try:
        mpda.train()
        assert not mpda.ego.training  # the frozen ego keeps its BN statistics
        fused, resized = mpda.fused_maps([torch.stack([ego_map, ego_map])], [np.array([[5.0, 2.0, 0.3]])])
        outputs, logits = mpda.decode_outputs(fused)
        loss = outputs[:, :3].sigmoid().mean() + mpda.discriminator(grad_reverse(resized[0])).mean()
        loss.backward()
        grads = {n: p.grad for n, p in mpda.trainable().named_parameters()}
        assert all(g is not None and torch.isfinite(g).all() for g in grads.values())
        assert grads["resizer.expand.weight"].abs().sum() > 0 and grads["attention.out.weight"].abs().sum() > 0
        assert all(p.grad is None for p in mpda.ego.parameters())
    finally:
        mpda.zero_grad(set_to_none=True)
        mpda.eval()


def test_the_shipped_weights_match_their_cards_and_are_small() -> None:
    for name, kind in (("tiny-pp", "detector"), ("mpda", "fusion operator")):
        card, tensors = load_weights(name)
        path = WEIGHTS_DIR / f"{name}.safetensors"
        assert card["kind"] == kind and card["weights_sha256"] == sha256_hex(path.read_bytes())
        assert path.stat().st_size < 5 * 2**20 and tensors
        assert "python -m hydra_plugins_example.train" in card["training_command"]
    assert load_weights("mpda")[0]["training"]["ego_weights_sha256"] == zoo.card(EGO).weights_sha256


def _copy_weights(tmp_path: Path) -> Path:
    root = tmp_path / "weights"
    shutil.copytree(WEIGHTS_DIR, root)
    return root


@pytest.mark.parametrize("name", ["tiny-pp", "mpda"])
def test_a_corrupted_weights_file_is_refused_naming_it(tmp_path: Path, name: str) -> None:
    root = _copy_weights(tmp_path)
    path = root / f"{name}.safetensors"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01  # one flipped bit in the tensor data
    path.write_bytes(bytes(data))
    factory = make_detector if name == "tiny-pp" else make_mpda
    with pytest.raises(WeightsError, match=f"weights of '{name}' are corrupt.*{re.escape(str(path))}$"):
        factory(device="cpu", root=root)
    path.write_bytes(b"")  # truncated to nothing
    with pytest.raises(WeightsError, match=re.escape(str(path))):
        factory(device="cpu", root=root)
    path.unlink()
    with pytest.raises(WeightsError, match=f"weights of '{name}' is missing: {re.escape(str(path))}"):
        factory(device="cpu", root=root)


def test_a_card_that_lies_is_refused_naming_it(tmp_path: Path) -> None:
    root = _copy_weights(tmp_path)
    card_path = root / "tiny-pp.json"
    card = json.loads(card_path.read_text())
    card["options"]["pillar"] = 0.4  # the weights would load into another model than the card says
    card_path.write_text(json.dumps(card))
    with pytest.raises(WeightsError, match=f"describes another model.*{re.escape(str(card_path))}$"):
        make_detector(device="cpu", root=root)
    card_path.write_text("{not json")
    with pytest.raises(WeightsError, match=f"not valid JSON.*{re.escape(str(card_path))}$"):
        make_detector(device="cpu", root=root)
    mpda_card = root / "mpda.json"
    card = json.loads(mpda_card.read_text())
    card["training"]["ego_weights_sha256"] = "0" * 64  # trained against another ego head
    mpda_card.write_text(json.dumps(card))
    with pytest.raises(WeightsError, match=f"trained against the ego 'pp-d0-s0'.*{re.escape(str(mpda_card))}$"):
        make_mpda(device="cpu", root=root)


def test_train_detector_refuses_a_model_of_another_name(tmp_path: Path) -> None:
    from hydra_env.training.config import TrainConfig
    from hydra_env.training.train_detector import train_detector

    config = TrainConfig(name="not-tiny", steps=1, out_dir=str(tmp_path))
    with pytest.raises(ValueError, match="model is named 'tiny-pp' but the run is 'not-tiny'"):
        train_detector(config, progress=False, model=build_tiny_pp())
    assert not (tmp_path / "not-tiny").exists()  # refused before anything was written


def test_the_entry_points_load_through_hydra_env_when_installed() -> None:
    from hydra_env.perception.plugin_models import load_plugin, plugins

    if "tiny-pp" not in plugins("detector") or "mpda" not in plugins("fusion operator"):
        pytest.skip("the package is importable but not installed (no entry points)")
    det = load_plugin("detector", "tiny-pp", device="cpu")
    assert det.info.name == "tiny-pp"
    fusion = load_plugin("fusion operator", "mpda", ego=zoo.load(EGO).info, device="cpu")
    assert isinstance(fusion, MPDA)
