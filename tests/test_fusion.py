"""Feature-level collaboration: warping to the ego frame, the naive adapter, pyramid fusion."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from hydra_env.geometry import se2_inverse, se2_transform_points
from hydra_env.perception.adapt import adapt, adapt_to
from hydra_env.perception.fusion import (
    Conv1x1,
    PyramidFusion,
    avg_pool,
    foreground_loss,
    masked_agent_softmax,
    sigmoid_focal_loss,
    weighted_agent_sum,
)
from hydra_env.perception.grid import BEVGrid
from hydra_env.perception.types import ModelInfo
from hydra_env.perception.warp import pose_to_theta, warp_mask, warp_to_ego

@pytest.fixture(scope="module", autouse=True)
def _one_thread() -> Iterator[None]:
    """Run this file single-threaded: its maps are small, so intra-op threads only add
    synchronisation, which on a shared 2-core machine with a busy neighbour makes it ~4x slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


GRID = BEVGrid(cell=0.8)  # PointPillars feature grid: 120 x 120 over [-48, 48] m
SMALL = BEVGrid(cell=4.0)  # 24 x 24, for the fast tests


def cell_of(grid: BEVGrid, x: float, y: float) -> tuple[int, int]:
    """(row, column) of the cell whose centre is the metric point (x, y)."""
    return int(round((y - grid.y_min) / grid.cell - 0.5)), int(round((x - grid.x_min) / grid.cell - 0.5))


def hot_map(grid: BEVGrid, row: int, col: int, channels: int = 1) -> torch.Tensor:
    f = torch.zeros(1, channels, grid.ny, grid.nx)
    f[0, :, row, col] = 1.0
    return f


def smooth_map(grid: BEVGrid, channels: int = 3, seed: int = 0) -> torch.Tensor:
    """A smooth random field (bilinear upsampling of a coarse random map)."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.randn(1, channels, grid.ny // 20, grid.nx // 20, generator=g)
    return F.interpolate(coarse, size=(grid.ny, grid.nx), mode="bicubic", align_corners=False)


# --------------------------------------------------------------------------------------- warp


def test_identity_pose_is_identity() -> None:
    f = torch.randn(2, 4, GRID.ny, GRID.nx)
    out = warp_to_ego(f, GRID, np.zeros((2, 3)))
    torch.testing.assert_close(out, f, atol=2e-4, rtol=0)  # float32 sampling coordinates: ~1e-5 cell
    assert bool(warp_mask(GRID, np.zeros((1, 3))).all())


# Sender hot cell at metric (10.0, -4.4): column (10 + 48) / 0.8 - 0.5 = 72, row (-4.4 + 48) / 0.8 - 0.5 = 54.
# Ego position R(yaw) p + t, cells worked out by hand:
#   t = (5.6, -2.4), yaw 0     -> (15.6, -6.8): column 79, row 51
#   yaw 90 deg                 -> (4.4, 10.0):  column 65, row 72
#   t = (5.6, -2.4), yaw 90    -> (10.0, 7.6):  column 72, row 69
@pytest.mark.parametrize(
    ("pose", "row", "col"),
    [((5.6, -2.4, 0.0), 51, 79), ((0.0, 0.0, math.pi / 2), 72, 65), ((5.6, -2.4, math.pi / 2), 69, 72)],
)
def test_hot_cell_lands_where_hand_computation_says(pose: tuple[float, float, float], row: int, col: int) -> None:
    assert cell_of(GRID, 10.0, -4.4) == (54, 72)
    out = warp_to_ego(hot_map(GRID, 54, 72), GRID, [pose])[0, 0]
    assert out[row, col].item() == pytest.approx(1.0, abs=1e-5)
    assert out.sum().item() == pytest.approx(1.0, abs=1e-5)
    # and it agrees with the SE(2) point transform of hydra_env.geometry
    x, y = se2_transform_points(np.array(pose), np.array([[10.0, -4.4]]))[0]
    assert cell_of(GRID, x, y) == (row, col)


# A non-square range off the origin: x in [-16, 80), y in [-24, 24) -> 60 rows x 120 columns. Hot cell at
# (10.0, -4.4): column (10 + 16) / 0.8 - 0.5 = 32, row (-4.4 + 24) / 0.8 - 0.5 = 24. With t = (5.6, -2.4) and a
# quarter turn it lands at (10.0, 7.6): column 32, row (7.6 + 24) / 0.8 - 0.5 = 39; with the turn alone at
# (4.4, 10.0): column 25, row 42.
OFFSET = BEVGrid(cell=0.8, x_min=-16.0, y_min=-24.0, x_max=80.0, y_max=24.0)


@pytest.mark.parametrize(
    ("pose", "row", "col"),
    [((5.6, -2.4, math.pi / 2), 39, 32), ((0.0, 0.0, math.pi / 2), 42, 25), ((8.0, 0.8, 0.0), 25, 42)],
)
def test_hot_cell_on_a_non_square_offset_grid(pose: tuple[float, float, float], row: int, col: int) -> None:
    assert (OFFSET.ny, OFFSET.nx) == (60, 120) and cell_of(OFFSET, 10.0, -4.4) == (24, 32)
    out = warp_to_ego(hot_map(OFFSET, 24, 32), OFFSET, [pose])[0, 0]
    assert out[row, col].item() == pytest.approx(1.0, abs=1e-5)
    assert out.sum().item() == pytest.approx(1.0, abs=1e-5)
    x, y = se2_transform_points(np.array(pose), np.array([[10.0, -4.4]]))[0]
    assert cell_of(OFFSET, x, y) == (row, col)


def test_hot_cell_centroid_for_a_generic_pose() -> None:
    """Off-grid poses: the bilinear blob's centroid sits at the transformed point (within a fraction of a cell)."""
    pose = np.array([-7.3, 3.1, 0.61])
    out = warp_to_ego(hot_map(GRID, 54, 72), GRID, pose[None])[0, 0].double()
    xs, ys = (torch.as_tensor(a) for a in GRID.cell_centers())
    w = out / out.sum()
    centroid = np.array([(w.sum(0) * xs).sum().item(), (w.sum(1) * ys).sum().item()])
    expect = se2_transform_points(pose, np.array([[10.0, -4.4]]))[0, :2]
    assert np.linalg.norm(centroid - expect) < 0.3 * GRID.cell


def test_warp_then_inverse_recovers_interior() -> None:
    f = smooth_map(GRID)
    pose = np.array([[7.3, -3.1, 0.4]])
    back = warp_to_ego(warp_to_ego(f, GRID, pose), GRID, se2_inverse(pose))
    # back(p) = f(p) where T p, the point the first warp must supply, is inside the range; the
    # region is eroded by 2 cells against the blending with zero padding at its border
    valid = warp_mask(GRID, se2_inverse(pose))
    interior = -F.max_pool2d(-F.pad(valid, (2, 2, 2, 2)), 5, stride=1) > 0.5  # outside the map is invalid
    interior = interior.expand_as(f)
    assert interior.float().mean() > 0.5
    err = (back - f)[interior].abs().max().item()
    assert err < 0.02 * f.abs().max().item()


def test_whole_cell_quarter_turn_round_trip_is_exact() -> None:
    f = torch.randn(1, 2, GRID.ny, GRID.nx)
    pose = np.array([[8.0, -4.0, math.pi / 2]])  # 10 and 5 cells, a quarter turn
    back = warp_to_ego(warp_to_ego(f, GRID, pose), GRID, se2_inverse(pose))
    keep = (warp_mask(GRID, se2_inverse(pose)) > 0).expand_as(f)  # cells whose round trip stays in range
    assert keep.float().mean() > 0.8
    torch.testing.assert_close(back[keep], f[keep], atol=2e-4, rtol=0)


def test_batch_of_poses_matches_single_warps() -> None:
    f = torch.randn(3, 2, SMALL.ny, SMALL.nx)
    poses = np.array([[0.0, 0.0, 0.0], [12.0, -4.0, 0.3], [-20.0, 8.0, -2.0]])
    out = warp_to_ego(f, SMALL, poses)
    for b in range(3):
        torch.testing.assert_close(out[b : b + 1], warp_to_ego(f[b : b + 1], SMALL, poses[b : b + 1]))
    mask = warp_mask(SMALL, poses)
    assert mask.shape == (3, 1, SMALL.ny, SMALL.nx)
    assert bool(mask[0].all()) and not bool(mask[1].all())


def test_warp_mask_marks_the_covered_region() -> None:
    # sender 9.6 m ahead: ego cells with x < -48 + 9.6 see nothing (the first 12 columns)
    mask = warp_mask(GRID, [(9.6, 0.0, 0.0)])[0, 0]
    assert not bool(mask[:, :12].any()) and bool(mask[:, 12:].all())
    ones = warp_to_ego(torch.ones(1, 1, GRID.ny, GRID.nx), GRID, [(9.6, 0.0, 0.0)])[0, 0]
    torch.testing.assert_close(ones, mask, atol=1e-5, rtol=0)


def test_theta_for_quarter_turn() -> None:
    """Hand value: yaw 90 deg, no shift, square range: n_s = R^T n_e, i.e. (u, v) -> (v, -u)."""
    theta = pose_to_theta(GRID, [(0.0, 0.0, math.pi / 2)])[0]
    torch.testing.assert_close(theta, torch.tensor([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]], dtype=torch.float64))


def test_warp_is_differentiable() -> None:
    f = torch.randn(2, 2, 6, 6, dtype=torch.float64, requires_grad=True)
    grid = BEVGrid(cell=16.0)
    poses = torch.tensor([[3.0, -5.0, 0.3], [1.0, 2.0, -1.1]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: warp_to_ego(x, grid, poses.detach()), (f,))
    warp_to_ego(f, grid, poses).square().sum().backward()
    assert poses.grad is not None and bool(torch.isfinite(poses.grad).all()) and poses.grad.abs().sum() > 0


def test_warp_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError):
        warp_to_ego(torch.zeros(1, 1, 10, 10), GRID, [(0.0, 0.0, 0.0)])
    with pytest.raises(ValueError):
        warp_to_ego(torch.zeros(2, 1, GRID.ny, GRID.nx), GRID, [(0.0, 0.0, 0.0)])
    with pytest.raises(ValueError):
        warp_to_ego(torch.zeros(1, 1, GRID.ny, GRID.nx), GRID, [(0.0, 0.0)])


# -------------------------------------------------------------------------------------- adapt

COARSE = BEVGrid(cell=1.2)  # 80 x 80


def test_adapt_shapes() -> None:
    assert adapt(torch.randn(2, 32, 80, 80), COARSE, 64, GRID).shape == (2, 64, 120, 120)
    assert adapt(torch.randn(128, 120, 120), GRID, 64, COARSE).shape == (64, 80, 80)
    assert adapt(torch.randn(1, 64, 240, 240), BEVGrid(cell=0.4), 64, GRID).shape == (1, 64, 120, 120)


def test_adapt_identity_returns_the_input() -> None:
    f = torch.randn(64, 120, 120)
    assert adapt(f, GRID, 64, GRID) is f
    f4 = torch.randn(2, 64, 120, 120)
    assert adapt(f4, BEVGrid(cell=0.8, cell_z=0.5), 64, GRID) is f4  # z cells do not matter for BEV maps


@pytest.mark.parametrize(("source", "target"), [(COARSE, GRID), (GRID, COARSE), (BEVGrid(cell=0.4), GRID)])
def test_adapt_constant_stays_constant(source: BEVGrid, target: BEVGrid) -> None:
    f = torch.full((1, 3, source.ny, source.nx), 2.5)
    torch.testing.assert_close(adapt(f, source, 3, target), torch.full((1, 3, target.ny, target.nx), 2.5))


def test_adapt_linear_ramp_matches_hand_values() -> None:
    xs, _ = COARSE.cell_centers()  # -47.4, -46.2, ..., 47.4
    f = torch.as_tensor(xs, dtype=torch.float32).expand(1, 1, COARSE.ny, COARSE.nx)
    out = adapt(f, COARSE, 1, GRID)[0, 0]
    # target centres -47.6, -46.8, ..., 47.6; interior ones reproduce the ramp, the outer half cells clamp
    assert out[5, 1].item() == pytest.approx(-46.8, abs=1e-4)
    assert out[5, 60].item() == pytest.approx(0.4, abs=1e-4)
    assert out[5, 118].item() == pytest.approx(46.8, abs=1e-4)
    assert out[5, 0].item() == pytest.approx(-47.4, abs=1e-4)
    assert out[5, 119].item() == pytest.approx(47.4, abs=1e-4)
    xt, _ = GRID.cell_centers()
    ramp = torch.as_tensor(xt[1:-1], dtype=torch.float32).expand(120, 118)
    torch.testing.assert_close(out[:, 1:-1], ramp, atol=1e-4, rtol=0)
    # over the same range this is exactly F.interpolate(bilinear, align_corners=False)
    torch.testing.assert_close(out, F.interpolate(f, size=(120, 120), mode="bilinear", align_corners=False)[0, 0])


def test_adapt_pads_and_cuts_channels() -> None:
    f = torch.randn(2, 48, 120, 120)
    padded = adapt(f, GRID, 64, GRID)
    assert padded.shape == (2, 64, 120, 120)
    assert torch.equal(padded[:, :48], f) and not bool(padded[:, 48:].any())
    cut = adapt(f, GRID, 16, GRID)
    assert torch.equal(cut, f[:, :16])


def test_adapt_other_range_is_zero_outside_the_source() -> None:
    wide = BEVGrid(cell=0.8, x_min=-64.0, y_min=-64.0, x_max=64.0, y_max=64.0)  # 160 x 160
    out = adapt(torch.ones(1, 1, 120, 120), GRID, 1, wide)[0, 0]
    assert out.shape == (160, 160)
    assert bool((out[20:140, 20:140] == 1).all()) and out.sum().item() == 120 * 120


def test_adapt_to_uses_model_metadata() -> None:
    second = ModelInfo("second_a", "second", "d0", 0, 128, BEVGrid(cell=0.4), (0.1, 0.1, 0.1))
    pillars = ModelInfo("pp_a", "pointpillars", "d0", 0, 64, GRID, (0.4, 0.4, 6.0))
    assert adapt_to(torch.randn(128, 240, 240), second, pillars).shape == (64, 120, 120)
    with pytest.raises(ValueError):
        adapt_to(torch.randn(64, 240, 240), second, pillars)


# ------------------------------------------------------------------------------------- fusion


@pytest.fixture(scope="module")
def fusion() -> PyramidFusion:
    torch.manual_seed(0)
    net = PyramidFusion(64, GRID).eval()
    # non-trivial BN statistics so eval mode is not close to identity scaling
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
    return net


def agent_maps(n: int, grid: BEVGrid = GRID, channels: int = 64, seed: int = 0) -> torch.Tensor:
    return torch.randn(n, channels, grid.ny, grid.nx, generator=torch.Generator().manual_seed(seed)).relu()


def test_fusion_shapes_and_size(fusion: PyramidFusion) -> None:
    x = agent_maps(4)
    with torch.no_grad():
        out = fusion(x, torch.ones(4, 1, 120, 120))
    assert out.fused.shape == (1, 64, 120, 120)
    assert [tuple(lg.shape) for lg in out.logits] == [(4, 1, 120, 120), (4, 1, 60, 60), (4, 1, 30, 30)]
    assert sum(p.numel() for p in fusion.parameters()) < 1_000_000
    with torch.no_grad():
        single = fusion(x[:1])
    assert single.fused.shape == (1, 64, 120, 120) and single.logits[0].shape == (1, 1, 120, 120)


def test_fusion_is_invariant_to_collaborator_order(fusion: PyramidFusion) -> None:
    x = agent_maps(4, seed=1)
    valid = warp_mask(GRID, [(0.0, 0.0, 0.0), (20.0, 0.0, 0.5), (-10.0, 30.0, 2.0), (0.0, -40.0, -1.0)])
    perm = [0, 3, 1, 2]
    with torch.no_grad():
        a = fusion(x, valid).fused
        b = fusion(x[perm], valid[perm]).fused
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_masked_out_collaborator_has_zero_weight(fusion: PyramidFusion) -> None:
    x = agent_maps(3, seed=2)
    valid = torch.ones(3, 1, 120, 120)
    valid[1:] = 0.0
    with torch.no_grad():
        both = fusion(x, valid)
        alone = fusion(x[:1], valid[:1])
        for lg, s in zip(both.logits, fusion.strides):
            w = fusion.agent_weights(lg, F.max_pool2d(valid, s) if s > 1 else valid)
            assert not bool(w[1:].any()) and bool((w[0] == 1).all())
    torch.testing.assert_close(both.fused, alone.fused, atol=1e-5, rtol=1e-5)


def test_partially_masked_collaborator_only_counts_where_valid(fusion: PyramidFusion) -> None:
    x = agent_maps(2, seed=3)
    valid = torch.ones(2, 1, 120, 120)
    valid[1, :, :, :60] = 0.0
    with torch.no_grad():
        out = fusion(x, valid).fused
        alone = fusion(x[:1]).fused
    # far from the collaborator's valid half (beyond the receptive field), the ego-only result holds
    torch.testing.assert_close(out[..., :20], alone[..., :20], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(out[..., 80:], alone[..., 80:])


def test_all_masked_pixel_gives_zero_weights_and_finite_gradients() -> None:
    scores = torch.randn(3, 1, 4, 4, requires_grad=True)
    valid = torch.ones(3, 1, 4, 4)
    valid[:, :, 0, 0] = 0.0
    w = masked_agent_softmax(scores, valid)
    assert not bool(w[:, :, 0, 0].any())
    torch.testing.assert_close(w[:, :, 1:].sum(0), torch.ones(1, 3, 4))
    (w * torch.randn_like(w)).sum().backward()
    assert bool(torch.isfinite(scores.grad).all())


def test_fusion_batches_a_list_of_samples(fusion: PyramidFusion) -> None:
    x1, x3 = agent_maps(1, seed=4), agent_maps(3, seed=5)
    v3 = warp_mask(GRID, [(0.0, 0.0, 0.0), (15.0, 5.0, 0.2), (-30.0, 0.0, 3.0)])
    with torch.no_grad():
        batched = fusion([x1, x3], [None, v3])
        one, three = fusion(x1), fusion(x3, v3)
    assert batched.fused.shape == (2, 64, 120, 120)
    torch.testing.assert_close(batched.fused[:1], one.fused, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(batched.fused[1:], three.fused, atol=1e-5, rtol=1e-5)
    assert batched.logits[0].shape == (4, 1, 120, 120)


def test_gradients_reach_every_parameter() -> None:
    torch.manual_seed(0)
    net = PyramidFusion(8, SMALL, channels=(8, 12, 16)).train()
    x = agent_maps(3, SMALL, 8, seed=6)
    valid = warp_mask(SMALL, [(0.0, 0.0, 0.0), (20.0, 0.0, 0.5), (-10.0, 30.0, 2.0)])
    out = net(x, valid)
    targets = (torch.rand(3, 1, SMALL.ny, SMALL.nx) > 0.9).float()
    loss = out.fused.square().mean() + foreground_loss(out.logits, targets)
    loss.backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert not missing


def test_fusion_learns_to_pass_a_collaborator_only_signal() -> None:
    """Channel 0 is 1 at some pixels in the collaborator's map only (0 in the ego's): trained jointly
    with a 1x1 probe head (standing in for the detection head), the fused map must carry it."""
    torch.manual_seed(0)
    net = PyramidFusion(8, SMALL, channels=(8, 12, 16)).train()
    head = torch.nn.Conv2d(8, 1, 1)
    opt = torch.optim.Adam([*net.parameters(), *head.parameters()], lr=3e-2)
    gen = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(40):
        x = torch.rand(2, 8, SMALL.ny, SMALL.nx, generator=gen)
        signal = (torch.rand(1, 1, SMALL.ny, SMALL.nx, generator=gen) > 0.8).float()
        x[:, 0] = 0.0
        x[1, 0] = signal[0, 0]
        loss = F.binary_cross_entropy_with_logits(head(net(x).fused), signal)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    final = float(np.mean(losses[-5:]))
    assert final < 0.5 * float(np.mean(losses[:3]))
    prior_only = -(0.2 * math.log(0.2) + 0.8 * math.log(0.8))  # best loss without looking at the signal
    assert final < 0.6 * prior_only


def test_bool_masks_work_like_float_masks(fusion: PyramidFusion) -> None:
    x = agent_maps(2, seed=8)
    valid = warp_mask(GRID, [(0.0, 0.0, 0.0), (30.0, -10.0, 1.0)])
    with torch.no_grad():
        torch.testing.assert_close(fusion(x, valid > 0).fused, fusion(x, valid).fused)


def test_decode_is_concat_then_1x1_shrink() -> None:
    """Two scales: the per-scale-1x1-before-upsampling decoder equals upsample + concat + 1x1 shrink."""
    torch.manual_seed(0)
    net = PyramidFusion(8, SMALL, channels=(8, 12), strides=(1, 2), blocks=(0, 1)).eval()
    f0, f1 = torch.randn(2, 8, 24, 24), torch.randn(2, 12, 12, 12)
    up = F.interpolate(f1, size=(24, 24), mode="bilinear", align_corners=False)
    weight = torch.cat([net.shrink[0].weight, net.shrink[1].weight], dim=1)  # the concat's 1x1 conv
    expect = F.relu(net.shrink_norm(F.conv2d(torch.cat([f0, up], dim=1), weight)))
    with torch.no_grad():
        torch.testing.assert_close(net.decode([f0, f1]), expect, atol=1e-5, rtol=1e-5)


def test_fast_kernels_match_torch_reference() -> None:
    x = torch.randn(3, 5, 8, 6)
    torch.testing.assert_close(avg_pool(x, 2), F.avg_pool2d(x, 2))
    assert avg_pool(x, 1) is x
    conv = Conv1x1(5, 4)
    torch.testing.assert_close(conv(x), F.conv2d(x, conv.weight, conv.bias), atol=1e-5, rtol=1e-5)
    xt = x.transpose(2, 3)  # not contiguous: the nn.Conv2d path
    torch.testing.assert_close(conv(xt), F.conv2d(xt, conv.weight, conv.bias), atol=1e-5, rtol=1e-5)
    w = torch.rand(3, 1, 8, 6)
    torch.testing.assert_close(weighted_agent_sum(x, w), (x * w).sum(0, keepdim=True), atol=1e-6, rtol=1e-6)


def test_foreground_loss_pools_targets_and_weights_scales() -> None:
    targets = torch.zeros(2, 1, 8, 8)
    targets[0, 0, 1, 1] = 1.0  # one positive; at stride 2 it covers coarse cell (0, 0), at stride 4 (0, 0)
    logits = [torch.zeros(2, 1, 8, 8), torch.zeros(2, 1, 4, 4), torch.zeros(2, 1, 2, 2)]
    loss = foreground_loss(logits, targets)
    # hand value: at logit 0, p = 0.5: positive 0.25 * 0.25 * ln2, negative 0.75 * 0.25 * ln2
    pos, neg = 0.25 * 0.25 * math.log(2.0), 0.75 * 0.25 * math.log(2.0)
    expect = 0.0
    for w, n in zip((0.4, 0.2, 0.1), (64, 16, 4)):
        agent0 = pos + (n - 1) * neg  # one positive: normaliser 1
        agent1 = n * neg  # no positives: normaliser clamped to 1
        expect += w * 0.5 * (agent0 + agent1)
    assert loss.item() == pytest.approx(expect, rel=1e-5)
    # confident correct logits give a much smaller loss than confident wrong ones
    good = [torch.where(F.max_pool2d(targets, 8 // lg.shape[-1]) > 0, 6.0, -6.0) for lg in logits]
    bad = [-g for g in good]
    assert foreground_loss(good, targets) < 1e-3 * foreground_loss(bad, targets)


def test_sigmoid_focal_loss_matches_definition() -> None:
    logits, t = torch.tensor([2.0, -1.0, 0.5]), torch.tensor([1.0, 0.0, 0.0])
    p = torch.sigmoid(logits)
    expect = torch.stack([
        -0.25 * (1 - p[0]) ** 2 * torch.log(p[0]),
        -0.75 * p[1] ** 2 * torch.log(1 - p[1]),
        -0.75 * p[2] ** 2 * torch.log(1 - p[2]),
    ])
    torch.testing.assert_close(sigmoid_focal_loss(logits, t), expect)


def test_fusion_rejects_bad_inputs(fusion: PyramidFusion) -> None:
    with pytest.raises(ValueError):
        fusion(torch.zeros(2, 32, 120, 120))
    with pytest.raises(ValueError):
        fusion(torch.zeros(2, 64, 120, 120), torch.ones(1, 1, 120, 120))
    with pytest.raises(ValueError):
        PyramidFusion(64, BEVGrid(cell=0.8), strides=(1, 2, 7))


def test_init_identity_makes_a_lone_agent_pass_through() -> None:
    torch.manual_seed(3)
    fusion = PyramidFusion(8, BEVGrid(cell=4.0), channels=(8, 8, 16))
    maps = torch.relu(torch.randn(5, 8, 24, 24) * 2.0 + 0.5)  # encoder maps end in a ReLU
    fusion.init_identity(maps)
    fusion.eval()
    with torch.no_grad():
        for m in maps:
            torch.testing.assert_close(fusion(m[None]).fused, m[None], atol=1e-5, rtol=1e-5)
    fusion.train()  # batch statistics of the calibration batch are the calibration statistics
    out = fusion(list(maps[:, None])).fused
    torch.testing.assert_close(out, maps, atol=1e-4, rtol=1e-4)
    # the coarse scales start switched off but still learn: their shrink slices get gradients
    out.sum().backward()
    assert all(float(conv.weight.grad.abs().sum()) > 0 for conv in fusion.shrink[1:])
    with pytest.raises(ValueError, match=r"\(N, 8, H, W\)"):
        fusion.init_identity(maps[:, :4])


# ----------------------------------------------------------------------------- residual fusion


def _residual_net(seed: int = 0) -> PyramidFusion:
    """A residual fusion with a non-zero (random) correction, as after training."""
    torch.manual_seed(seed)
    net = PyramidFusion(8, SMALL, channels=(8, 12, 16), residual=True).eval()
    with torch.no_grad():
        for conv in net.shrink:
            conv.weight.normal_(0.0, 0.2)
        net.residual_scale.uniform_(0.5, 2.0)
    return net


def test_residual_fusion_of_a_lone_agent_is_its_map_bit_for_bit() -> None:
    """With no collaborator (or only masked-out ones at no cell) the fused map *is* the ego's map,
    whatever the weights: the detector's head then decodes it exactly as the detector does."""
    net = _residual_net()
    x = agent_maps(1, SMALL, 8, seed=9)
    with torch.no_grad():
        assert torch.equal(net(x).fused, x)
        assert torch.equal(net(x, torch.ones(1, 1, SMALL.ny, SMALL.nx)).fused, x)
        both = net([x, agent_maps(3, SMALL, 8, seed=10)]).fused
    assert torch.equal(both[:1], x) and not torch.equal(both[1:], x)


def test_residual_fusion_adds_the_decoded_difference_to_the_ego_map() -> None:
    """Hand-assembled: relu(ego + scale * D(fused_s - ego_s)), D the linear top-down decoder."""
    net = _residual_net(1)
    x = agent_maps(2, SMALL, 8, seed=11)
    valid = warp_mask(SMALL, [(0.0, 0.0, 0.0), (10.0, -4.0, 0.4)])
    with torch.no_grad():
        out = net(x, valid).fused
        pyramid = net.multiscale(x)
        logits = [head(p) for head, p in zip(net.confidence, pyramid)]
        diffs = []
        for p, lg, s in zip(pyramid, logits, net.strides):
            v = valid if s == 1 else F.max_pool2d(valid, s)
            w = masked_agent_softmax(torch.sigmoid(lg), v)
            diffs.append((w * p).sum(0, keepdim=True) - p[:1])
        t = net.shrink[2](diffs[2])
        t = net.shrink[1](diffs[1]) + F.interpolate(t, size=diffs[1].shape[-2:], mode="bilinear", align_corners=False)
        t = net.shrink[0](diffs[0]) + F.interpolate(t, size=diffs[0].shape[-2:], mode="bilinear", align_corners=False)
        expect = F.relu(x[:1] + net.residual_scale * t)
    torch.testing.assert_close(out, expect, atol=1e-5, rtol=1e-5)


def test_residual_fusion_starts_as_the_identity_and_learns() -> None:
    """init_identity zeroes the correction and sets its scale to the maps' std; gradients reach the
    whole pyramid once the shrink has moved off zero."""
    torch.manual_seed(0)
    net = PyramidFusion(8, SMALL, channels=(8, 12, 16), residual=True).train()
    x = agent_maps(3, SMALL, 8, seed=12)
    net.init_identity(x)
    torch.testing.assert_close(net.residual_scale.flatten(), x.double().std(dim=(0, 2, 3), correction=0).float())
    valid = warp_mask(SMALL, [(0.0, 0.0, 0.0), (20.0, 0.0, 0.5), (-10.0, 30.0, 2.0)])
    assert torch.equal(net(x, valid).fused, x[:1])
    assert not hasattr(net, "shrink_norm")
    with torch.no_grad():
        for conv in net.shrink:
            conv.weight.normal_(0.0, 0.1)
    targets = (torch.rand(3, 1, SMALL.ny, SMALL.nx) > 0.9).float()
    out = net(x, valid)
    (out.fused.square().mean() + foreground_loss(out.logits, targets)).backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert not missing
    with pytest.raises(TypeError, match="residual"):
        PyramidFusion(8, SMALL, residual=1)  # type: ignore[arg-type]
