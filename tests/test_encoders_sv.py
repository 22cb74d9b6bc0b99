"""SECOND / VoxelNet encoders and the pure-torch sparse conv library they run on.

Sparse convs are checked against ``F.conv3d`` on small random dense volumes (values, active sites
and gradients), both neighbour-lookup paths and both rulebook-apply paths; the encoders for the
``BEVEncoder`` contract (shapes, grids, empty input, batch independence, determinism, range crop),
the eval-mode BN folding against the plain layers, and a short fit of an occupancy probe.
"""

from __future__ import annotations

import zlib

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from hydra_env.perception import sparse as sp
from hydra_env.perception.encoder import BEVEncoder
from hydra_env.perception.grid import BEVGrid, base_frame_points, crop_to_range, range_mask
from hydra_env.perception.second import SecondEncoder
from hydra_env.perception.sparse import (ConvBNReLU2d, SparseConv3d, SparseConvBNReLU, SparseTensor, SubMConv3d,
                                         block_conv_transpose2d, dense_weight, voxelize)
from hydra_env.perception.voxelnet import VFELayer, VoxelNetEncoder

ATOL = 1e-5


def random_volume(gen: torch.Generator, batch: int, channels: int, shape: tuple[int, int, int],
                  density: float = 0.25) -> torch.Tensor:
    """A dense ``(B, C, D, H, W)`` float32 volume, non-zero (all channels) at ~``density`` of the sites."""
    vals = torch.randn(batch, channels, *shape, generator=gen)
    mask = torch.rand(batch, 1, *shape, generator=gen) < density
    return vals * mask


def active_mask(x: SparseTensor) -> torch.Tensor:
    """``(B, D, H, W)`` bool: the sites of ``x``."""
    m = torch.zeros(x.batch_size, *x.spatial_shape, dtype=torch.bool)
    m[tuple(x.coords.T)] = True
    return m


@pytest.fixture(params=["dense-table", "searchsorted"])
def lookup_path(request, monkeypatch):
    """Run a test with neighbours found in the dense table and, again, by binary search."""
    if request.param == "searchsorted":
        monkeypatch.setattr(sp, "DENSE_TABLE_LIMIT", 0)
    return request.param


@pytest.fixture(params=["gather-all", "per-offset"])
def apply_path(request, monkeypatch):
    """Run a test with both rulebook-apply strategies (one gather vs a loop over offsets)."""
    monkeypatch.setattr(sp, "GATHER_ALL_LIMIT", 1 << 40 if request.param == "gather-all" else 0)
    return request.param


# --------------------------------------------------------------------------------------------- sparse convs

STRIDED_CASES = [  # kernel, stride, padding, spatial shape
    (3, 1, 1, (5, 6, 7)),
    (3, 2, 1, (5, 6, 7)),
    (3, 2, 0, (7, 7, 7)),
    (2, 2, 0, (5, 6, 7)),  # kernel = stride: the block path, trailing odd slice dropped as by conv3d
    (2, 2, (1, 0, 0), (5, 6, 8)),
    ((3, 1, 1), (2, 1, 1), (1, 0, 0), (6, 4, 5)),  # SECOND's z-compression
    ((2, 3, 3), (2, 3, 3), 0, (4, 9, 9)),  # VoxelNet's middle conv
    ((1, 3, 3), 1, (0, 1, 1), (4, 8, 6)),
    (5, 3, 2, (5, 6, 7)),
    (1, 1, 0, (4, 5, 6)),
]


@pytest.mark.parametrize("kernel,stride,padding,shape", STRIDED_CASES)
def test_sparse_conv_equals_dense_conv3d(kernel, stride, padding, shape, lookup_path, apply_path):
    gen = torch.Generator().manual_seed(zlib.crc32(repr((kernel, stride, padding)).encode()))
    dense = random_volume(gen, 2, 3, shape)
    x = SparseTensor.from_dense(dense)
    conv = SparseConv3d(3, 4, kernel, stride, padding)
    y = conv(x)
    ref = F.conv3d(dense, dense_weight(conv.weight, conv.kernel_size), stride=conv.stride, padding=conv.padding)
    assert y.spatial_shape == tuple(ref.shape[2:])
    torch.testing.assert_close(y.to_dense(), ref, atol=ATOL, rtol=0)
    # output sites: exactly where the dense conv can be non-zero (generic random inputs: where it is)
    assert torch.equal(active_mask(y), (ref != 0).any(dim=1))
    keys = y.keys()
    assert torch.all(keys[1:] > keys[:-1]), "coords must stay sorted and unique"


@pytest.mark.parametrize("kernel", [3, (1, 3, 3), (3, 1, 5), 5, 1])
def test_submanifold_conv_equals_masked_dense_conv3d(kernel, lookup_path, apply_path):
    gen = torch.Generator().manual_seed(7)
    dense = random_volume(gen, 2, 3, (5, 6, 7))
    x = SparseTensor.from_dense(dense)
    conv = SubMConv3d(3, 4, kernel)
    y = conv(x)
    pad = tuple(k // 2 for k in conv.kernel_size)
    ref = F.conv3d(dense, dense_weight(conv.weight, conv.kernel_size), padding=pad)
    ref = ref * (dense != 0).any(dim=1, keepdim=True)
    assert torch.equal(y.coords, x.coords)
    torch.testing.assert_close(y.to_dense(), ref, atol=ATOL, rtol=0)


@pytest.mark.parametrize("make", [lambda: SubMConv3d(3, 5, 3), lambda: SparseConv3d(3, 5, 3, 2, 1),
                                  lambda: SparseConv3d(3, 5, 2, 2, 0)], ids=["subm", "conv-k3s2", "conv-k2s2"])
def test_sparse_conv_gradients_equal_dense(make, apply_path):
    gen = torch.Generator().manual_seed(3)
    dense = random_volume(gen, 2, 3, (5, 6, 7)).double()
    x0 = SparseTensor.from_dense(dense)
    conv = make().double()
    feats = x0.features.clone().requires_grad_(True)
    y = conv(x0.replace_features(feats))
    target = torch.randn(y.features.shape, generator=gen, dtype=torch.float64)
    (y.features * target).sum().backward()

    dense_in = dense.clone().requires_grad_(True)
    w = dense_weight(conv.weight, conv.kernel_size).detach().requires_grad_(True)
    if isinstance(conv, SubMConv3d):
        out = F.conv3d(dense_in, w, padding=tuple(k // 2 for k in conv.kernel_size))
    else:
        out = F.conv3d(dense_in, w, stride=conv.stride, padding=conv.padding)
    out = out.permute(0, 2, 3, 4, 1)[tuple(y.coords.T)]  # the sparse output sites, (N_out, C)
    (out * target).sum().backward()
    grad_at_sites = dense_in.grad.permute(0, 2, 3, 4, 1)[tuple(x0.coords.T)]
    torch.testing.assert_close(feats.grad, grad_at_sites, atol=ATOL, rtol=0)
    torch.testing.assert_close(dense_weight(conv.weight.grad, conv.kernel_size), w.grad, atol=ATOL, rtol=0)


def test_sparse_conv_bias_and_empty_input():
    gen = torch.Generator().manual_seed(1)
    dense = random_volume(gen, 1, 2, (4, 5, 6))
    x = SparseTensor.from_dense(dense)
    conv = SubMConv3d(2, 3, 3)
    bias = torch.tensor([0.5, -1.0, 2.0])
    torch.testing.assert_close(conv(x, bias=bias).features, conv(x).features + bias, atol=ATOL, rtol=0)
    empty = SparseTensor(torch.zeros(0, 4, dtype=torch.long), torch.zeros(0, 2), (4, 5, 6), 2)
    for layer in (SubMConv3d(2, 3, 3), SparseConv3d(2, 3, 3, 2, 1), SparseConv3d(2, 3, 2, 2)):
        y = layer(empty)
        assert y.features.shape == (0, 3)
        assert y.to_dense().shape[:2] == (2, 3) and not y.to_dense().any()


def test_block_conv_transpose_equals_library_op():
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(2, 5, 4, 6, generator=gen)
    for k in (2, 3):
        w = torch.randn(5, 7, k, k, generator=gen)
        b = torch.randn(7, generator=gen)
        torch.testing.assert_close(block_conv_transpose2d(x, w, b), F.conv_transpose2d(x, w, b, stride=k),
                                   atol=ATOL, rtol=0)


def _randomise_bn(module: torch.nn.Module, gen: torch.Generator) -> None:
    """Non-trivial running statistics and affine parameters in every BN of ``module``."""
    for m in module.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_mean.copy_(torch.randn(m.num_features, generator=gen))
            m.running_var.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
            m.weight.data.copy_(torch.randn(m.num_features, generator=gen))
            m.bias.data.copy_(torch.randn(m.num_features, generator=gen))


def test_eval_bn_folding_matches_unfolded_layers():
    gen = torch.Generator().manual_seed(4)
    # sparse conv + BN + ReLU
    x = SparseTensor.from_dense(random_volume(gen, 1, 3, (4, 6, 6)))
    block = SparseConvBNReLU(SubMConv3d(3, 4, 3))
    _randomise_bn(block, gen)
    block.eval()
    ref = torch.relu(block.bn(block.conv(x).features))
    torch.testing.assert_close(block(x).features, ref, atol=ATOL, rtol=1e-5)
    # dense conv / transposed conv + BN + ReLU
    img = torch.randn(2, 3, 8, 8, generator=gen)
    for layer in (ConvBNReLU2d(3, 5), ConvBNReLU2d(3, 5, stride=2), ConvBNReLU2d(3, 5, 2, 2, transposed=True)):
        _randomise_bn(layer, gen)
        layer.eval()
        conv_out = (F.conv_transpose2d(img, layer.conv.weight, stride=2) if layer.transposed
                    else layer.conv(img))
        torch.testing.assert_close(layer(img), torch.relu(layer.bn(conv_out)), atol=ATOL, rtol=1e-5)
    # VFE layer: folded eval path vs its training-path formula evaluated with running stats
    pts = torch.rand(50, 4, generator=gen) * torch.tensor([10.0, 10.0, 4.0, 1.0]) - torch.tensor([5.0, 5.0, 0.0, 0.0])
    vox = voxelize([pts], BEVGrid(cell=2.0, cell_z=3.0))
    layer = VFELayer(6, 8)
    _randomise_bn(layer, gen)
    point, voxel = torch.randn(len(pts), 3, generator=gen), torch.randn(len(vox.coords), 3, generator=gen)
    layer.eval()
    got_point, got_voxel = layer(point, voxel, vox)
    full = torch.cat([point, voxel[vox.point_voxel]], dim=1)
    want = torch.relu(layer.norm(layer.linear(full)))
    torch.testing.assert_close(got_point, want, atol=ATOL, rtol=1e-5)
    torch.testing.assert_close(got_voxel, vox.max(want), atol=ATOL, rtol=1e-5)


def test_voxelize_matches_numpy_grid_logic():
    gen = np.random.default_rng(0)
    pts = gen.uniform([-60, -60, -2, 0], [60, 60, 7, 1], size=(3000, 4)).astype(np.float32)
    grid = BEVGrid(cell=0.4, cell_z=3.0)
    vox = voxelize([torch.from_numpy(pts)], grid)
    kept = crop_to_range(pts, grid)
    idx = grid.voxel_coords(kept)
    uniq, counts = np.unique(idx, axis=0, return_counts=True)  # lexicographic (z, y, x), as our keys
    np.testing.assert_array_equal(vox.coords[:, 1:].numpy(), uniq)
    np.testing.assert_array_equal(vox.counts.numpy(), counts)
    np.testing.assert_array_equal(vox.coords[vox.point_voxel, 1:].numpy(), idx)


# --------------------------------------------------------------------------------------------- encoders

ENCODERS = [
    pytest.param(SecondEncoder, "second", 128, 0.8, (0.2, 0.2, 0.4), id="second"),
    pytest.param(VoxelNetEncoder, "voxelnet", 96, 1.2, (0.4, 0.4, 3.0), id="voxelnet"),
]


@pytest.fixture(scope="module")
def scans() -> list[torch.Tensor]:
    """Three real base-frame scans (~30k points each) of the first synthetic frame."""
    from hydra_env.data import DatasetConfig, SyntheticDataset

    frame = SyntheticDataset(DatasetConfig(seed=0, num_sequences=1, num_frames=1)).frame(0, 0)
    return [torch.from_numpy(base_frame_points(frame.scan(a, "d0").points, frame.agent_sensor_heights[a]))
            for a in range(3)]


def make(cls: type[BEVEncoder], seed: int = 0) -> BEVEncoder:
    torch.manual_seed(seed)
    return cls().eval()


@pytest.mark.parametrize("cls,arch,channels,cell,voxel", ENCODERS)
def test_encoder_contract_shapes_and_grids(cls, arch, channels, cell, voxel, scans):
    enc = make(cls)
    assert isinstance(enc, BEVEncoder)
    assert enc.arch == arch and enc.out_channels == channels and enc.voxel_size == voxel
    assert enc.out_grid == BEVGrid(cell=cell)
    with torch.no_grad():
        out = enc(scans[:2])
    assert out.shape == (2, channels, enc.out_grid.ny, enc.out_grid.nx)
    assert out.dtype == torch.float32 and torch.isfinite(out).all() and out.abs().sum() > 0
    n_params = sum(p.numel() for p in enc.parameters())
    assert n_params * 4 < 2 * 2**20, f"{n_params} parameters: weights should stay well under 5 MB"


@pytest.mark.parametrize("cls,arch,channels,cell,voxel", ENCODERS)
def test_encoder_empty_point_clouds(cls, arch, channels, cell, voxel, scans):
    enc = make(cls)
    empty = torch.zeros(0, 4)
    with torch.no_grad():
        out = enc([empty])
        mixed = enc([empty, scans[0]])
        alone = enc([scans[0]])
    assert out.shape == (1, channels, enc.out_grid.ny, enc.out_grid.nx) and torch.isfinite(out).all()
    torch.testing.assert_close(mixed[0], out[0], atol=ATOL, rtol=0)
    torch.testing.assert_close(mixed[1], alone[0], atol=ATOL, rtol=0)
    enc.train()  # batch statistics with no / one active site must not crash either
    out = enc([empty, torch.tensor([[1.0, 2.0, 1.0, 0.5]])])
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("cls,arch,channels,cell,voxel", ENCODERS)
def test_encoder_batch_independence_and_determinism(cls, arch, channels, cell, voxel, scans):
    enc = make(cls)
    with torch.no_grad():
        both = enc(scans[:2])
        first, second = enc([scans[0]]), enc([scans[1]])
        again = enc(scans[:2])
        other = make(cls)(scans[:2])
    torch.testing.assert_close(both[0], first[0], atol=ATOL, rtol=0)
    torch.testing.assert_close(both[1], second[0], atol=ATOL, rtol=0)
    assert torch.equal(both, again), "eval forward must be deterministic"
    assert torch.equal(both, other), "same seed -> same weights -> same output"


@pytest.mark.parametrize("cls,arch,channels,cell,voxel", ENCODERS)
def test_encoder_inference_path_equals_autograd_path(cls, arch, channels, cell, voxel, scans):
    """Under no_grad the encoders take in-place / fused shortcuts; they give the same ``F``."""
    enc = make(cls)
    _randomise_bn(enc, torch.Generator().manual_seed(5))
    with torch.no_grad():
        fast = enc(scans[:2])
    slow = enc(scans[:2])
    assert slow.requires_grad
    torch.testing.assert_close(fast, slow.detach(), atol=ATOL, rtol=1e-5)


@pytest.mark.parametrize("cls,arch,channels,cell,voxel", ENCODERS)
def test_encoder_ignores_points_outside_the_range(cls, arch, channels, cell, voxel, scans):
    enc = make(cls)
    far = torch.tensor([[60.0, 0.0, 1.0, 0.5], [0.0, -48.01, 1.0, 0.5], [10.0, 10.0, 5.0, 0.5],
                        [10.0, 10.0, -1.5, 0.5], [48.0, 3.0, 0.5, 0.9], [float("nan"), 0.0, 1.0, 0.5],
                        [-500.0, 200.0, 30.0, 1.0]])
    noisy = torch.cat([scans[0][:5000], far, scans[0][5000:]])
    with torch.no_grad():
        torch.testing.assert_close(enc([noisy]), enc([scans[0]]), atol=0, rtol=0)
        # float64 input is accepted and cast
        torch.testing.assert_close(enc([scans[0].double()]), enc([scans[0]]), atol=0, rtol=0)


def occupancy(points: torch.Tensor, grid: BEVGrid) -> torch.Tensor:
    """``(ny, nx)`` float target: 1 where a point above 0.3 m (not ground) falls in the cell."""
    p = points[range_mask(points, grid) & (points[:, 2] > 0.3)]
    ix = ((p[:, 0] - grid.x_min) / grid.cell).long().clamp(0, grid.nx - 1)
    iy = ((p[:, 1] - grid.y_min) / grid.cell).long().clamp(0, grid.ny - 1)
    out = torch.zeros(grid.ny, grid.nx)
    out[iy, ix] = 1.0
    return out


@pytest.mark.parametrize("cls,arch,channels,cell,voxel", ENCODERS)
def test_encoder_trains_an_occupancy_probe(cls, arch, channels, cell, voxel, scans):
    """Encoder + a zero-initialised 1x1 conv head fit the above-ground occupancy of 2 scans.

    With balanced class weights the best constant prediction is the zero head's loss, so halving it
    takes features that tell occupied cells apart: gradients must flow through the whole encoder.
    """
    torch.manual_seed(0)
    enc = cls().train()
    head = torch.nn.Conv2d(channels, 1, 1)
    torch.nn.init.zeros_(head.weight)
    torch.nn.init.zeros_(head.bias)
    batch = [s[::4] for s in scans[:2]]  # ~7k points each keeps the test fast
    target = torch.stack([occupancy(s, enc.out_grid) for s in batch])[:, None]
    pos_weight = (target.numel() - target.sum()) / target.sum()
    opt = torch.optim.Adam([*enc.parameters(), *head.parameters()], lr=1e-2)
    losses = []
    for _ in range(20):
        logits = head(enc(batch))
        loss = F.binary_cross_entropy_with_logits(logits, target, pos_weight=pos_weight)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    grads = [p.grad for p in enc.parameters()]
    assert all(g is not None and torch.isfinite(g).all() and g.abs().sum() > 0 for g in grads), \
        "every parameter gets a gradient"
    assert losses[-1] < 0.5 * losses[0], f"loss {losses[0]:.3f} -> {losses[-1]:.3f}"
