"""HEAL-style pyramid fusion (Lu et al., ICLR 2024), scaled down to run on a CPU.

Stage 1 of HyDRA fuses the ego's BEV map with the maps of the agents routed to intermediate
fusion, all already warped into the ego frame (:func:`hydra_env.perception.warp.warp_to_ego`):

1. a small pyramid backbone runs on every agent's map: scale 0 is the map itself (stride 1),
   each further scale (strides 2 and 4 by default) 2x2 average pooling, a 1x1 conv where the
   channels grow, and a depthwise-separable residual block;
2. at each scale a 1x1 conv gives every agent a per-pixel foreground-confidence logit; the
   agents' features at that scale are summed with weights ``softmax_agents(sigmoid(logit))``
   (HEAL's choice, which keeps any agent's weight within a factor ``e`` of another's) or, with
   ``weighting="logit"``, ``softmax_agents(logit)``; pixels where an agent's warped map is invalid
   get weight exactly zero;
3. the fused scales are upsampled back to stride 1 (bilinear), concatenated and shrunk by a 1x1
   conv + BN + ReLU to ``in_channels`` channels, so the fused map has the ego encoder's shape and
   the ego's single-agent head design applies to it.

``residual=True`` (an extension beyond HEAL, see ``docs/benchmarks.md``) makes the collaborators
*add* to the ego's map instead of replacing it: ``fused = relu(ego + s * D(f - e))`` where, per
scale, ``f`` is the fused and ``e`` the ego's own pyramid features, ``D`` the same top-down
upsample + 1x1 shrink (no BN) and ``s`` a fixed per-channel scale (the encoder maps' std). With no
collaborator ``f == e`` exactly, so the fused map *is* the ego's map and the detector's head decodes
it exactly as the detector does; the shrink starts at zero, so training starts there too.

The confidence logits are supervised with :func:`foreground_loss` (HEAL's occupancy loss: focal
loss on max-pooled foreground targets, scale weights 0.4, 0.2, 0.1).

Departures from HEAL, for a CPU budget of ~15 ms for 1 ego + 3 collaborators at 120 x 120 with
2 threads (``benchmarks/bench_fusion.py``):

- depthwise-separable blocks instead of ResNeXt layers, one per coarse scale and none at stride 1
  by default, and 2x2 average pooling instead of strided convs: on full-resolution NCHW maps of 4
  agents a depthwise conv alone costs about as much as the whole default net;
- no normalisation inside the pyramid (conv biases, He init), so an agent's pyramid features never
  depend on which other agents are in the batch, in training as well as in eval; the only BN is
  on the fused output;
- the concat + 1x1 shrink is evaluated top-down (``t = W_s f_s + up(t)``, see
  :meth:`PyramidFusion.decode`), which upsamples one ``C_out``-channel map per step instead of
  every scale's channels.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from hydra_env.core.checks import is_finite_real, is_int, show
from hydra_env.perception.grid import BEVGrid

__all__ = [
    "Conv1x1",
    "FusionOutput",
    "MAX_FUSION_BLOCKS",
    "MAX_FUSION_CHANNELS",
    "MAX_FUSION_PARAMETERS",
    "MAX_FUSION_SCALES",
    "PyramidFusion",
    "SCALE_WEIGHTS",
    "check_pyramid",
    "foreground_loss",
    "pyramid_parameters",
    "masked_agent_softmax",
    "sigmoid_focal_loss",
    "weighted_agent_sum",
]

SCALE_WEIGHTS: tuple[float, ...] = (0.4, 0.2, 0.1)
"""HEAL's weights of the occupancy loss at strides 1, 2, 4."""

MAX_FUSION_SCALES = 8
"""Most pyramid scales (``len(channels)``): the shipped net has 3 (strides 1, 2, 4), HEAL's 3; the
strides must each divide the next and the grid, so a 120-cell grid allows at most 6 anyway."""
MAX_FUSION_CHANNELS = 1024
"""Most channels of any pyramid scale and of the input map: the shipped net's widest scale has 96,
HEAL's full-size one 256; ten times the shipped width still builds in well under a second, while a
zoo card asking for ``2e6`` channels (8 TB of 1x1 weights) is refused before anything is built."""
MAX_FUSION_BLOCKS = 8
"""Most residual blocks of one scale: the shipped net has 0 or 1, HEAL's ResNeXt 3 to 5; a card
asking for ``10**7`` (ten million modules, hours and gigabytes to build) is refused."""
MAX_FUSION_PARAMETERS = 2**24
"""Most parameters of one pyramid fusion net (about 16.8 M, 64 MiB of float32), counted from its
options (:func:`pyramid_parameters`) before a module is built: the shipped net has 36 k, a
full-size HEAL pyramid about 10 M. The per-option bounds alone would allow some 80 M (a card whose
weights then could not fit under the zoo's 256 MiB weights cap)."""

_MASKED_LOGIT = -1e9  # finite, so an all-masked pixel gives zero weights (not NaN) and finite gradients


class FusionOutput(NamedTuple):
    """``fused (B, C_out, H, W)``; ``logits[s]`` ``(sum N_b, 1, H / stride_s, W / stride_s)``, the
    per-agent confidence logits at scale ``s``, agents of all samples concatenated in input order."""

    fused: torch.Tensor
    logits: list[torch.Tensor]


class Conv1x1(nn.Conv2d):
    """A 1x1 ``nn.Conv2d`` (same parameters and state dict) evaluated as one batched matmul.

    On CPU, oneDNN handles thin 1x1 convs badly: the 64 -> 1 confidence conv on 4 agents at
    120 x 120 takes ~1.2 ms with 2 threads against ~0.13 ms as ``baddbmm``; wider ones are on par.
    """

    def __init__(self, cin: int, cout: int, bias: bool = True) -> None:
        super().__init__(cin, cout, 1, bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 4 or not x.is_contiguous():
            return super().forward(x)
        n, c, h, w = x.shape
        weight = self.weight.view(1, self.out_channels, c).expand(n, -1, -1)
        flat = x.view(n, c, h * w)
        if self.bias is None:
            out = torch.bmm(weight, flat)
        else:
            out = torch.baddbmm(self.bias.view(1, self.out_channels, 1), weight, flat)
        return out.view(n, self.out_channels, h, w)


def _conv(cin: int, cout: int, kernel: int = 1, groups: int = 1, bias: bool = True) -> nn.Conv2d:
    """Conv with He initialisation for the ReLU that follows (there is no normalisation inside the
    pyramid, so every agent's features are independent of the other agents, in training too)."""
    if kernel == 1 and groups == 1:
        conv: nn.Conv2d = Conv1x1(cin, cout, bias=bias)
    else:
        conv = nn.Conv2d(cin, cout, kernel, 1, kernel // 2, groups=groups, bias=bias)
    nn.init.kaiming_normal_(conv.weight, mode="fan_in", nonlinearity="relu")
    if conv.bias is not None:
        nn.init.zeros_(conv.bias)
    return conv


class SeparableBlock(nn.Module):
    """Residual block ``relu(x + pw(relu(dw3x3(x))))``; ``pointwise=False`` drops the 1x1 (a
    depthwise-only block, the only kind affordable at full resolution)."""

    def __init__(self, channels: int, pointwise: bool = True) -> None:
        super().__init__()
        self.depthwise = _conv(channels, channels, 3, groups=channels)
        self.pointwise = _conv(channels, channels) if pointwise else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.depthwise(x)
        if self.pointwise is not None:
            y = self.pointwise(y.relu_())
        return y.add_(x).relu_()


def avg_pool(x: torch.Tensor, stride: int) -> torch.Tensor:
    """``F.avg_pool2d(x, stride)``; for stride 2 as two pairwise adds of strided views, about 4x
    faster on CPU for NCHW maps (where the pooling kernel and depthwise convs are slow)."""
    if stride == 1:
        return x
    n, c, h, w = x.shape
    if stride != 2 or h % 2 or w % 2:
        return F.avg_pool2d(x, stride)
    rows = x.reshape(n, c, h // 2, 2 * w)
    pairs = (rows[..., :w] + rows[..., w:]).view(n, c, h // 2, w // 2, 2)  # rows 2i + 2i+1
    return (pairs[..., 0] + pairs[..., 1]).mul_(0.25)


class PyramidStage(nn.Module):
    """One pyramid scale: ``stride`` x ``stride`` average pooling, a 1x1 + ReLU if the channels
    change, then ``blocks`` :class:`SeparableBlock` s (whose depthwise 3x3 does the learned spatial
    filtering; a learned stride-2 depthwise conv on full-resolution NCHW maps costs ~5x more)."""

    def __init__(self, cin: int, cout: int, stride: int, blocks: int, pointwise: bool = True) -> None:
        super().__init__()
        self.stride = stride
        self.project = _conv(cin, cout) if cin != cout else None
        self.blocks = nn.Sequential(*(SeparableBlock(cout, pointwise) for _ in range(blocks)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = avg_pool(x, self.stride)
        if self.project is not None:
            x = self.project(x).relu_()
        return self.blocks(x)


def masked_agent_softmax(scores: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
    """Per-pixel softmax over agents (dim 0) of ``scores (N, 1, H, W)``, with weight exactly 0
    where ``valid`` is 0; a pixel no agent covers gets all-zero weights."""
    if valid is None:
        return torch.softmax(scores, dim=0)
    keep = valid > 0
    w = torch.softmax(scores.masked_fill(~keep, _MASKED_LOGIT), dim=0)
    return w * keep.to(w.dtype)


def weighted_agent_sum(x: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """``sum_n weights[n] * x[n]``: ``(N, C, H, W)``, ``(N, 1, H, W)`` -> ``(1, C, H, W)``.

    Accumulates in place agent by agent, which avoids an ``(N, C, H, W)`` temporary (half the
    memory traffic of ``(x * weights).sum(0)`` at full resolution)."""
    out = x[:1] * weights[:1]
    for i in range(1, len(x)):
        out = out.addcmul_(x[i : i + 1], weights[i : i + 1])
    return out


class PyramidFusion(nn.Module):
    """Pyramid fusion of the ego's and its collaborators' maps, already warped into the ego frame.

    ``forward(features, valid=None)``: ``features (N, C, H, W)`` with ``N >= 1`` agents, index 0
    the ego (the fusion is symmetric in the agents, so order only matters for the logits' order),
    or a list of such tensors, one per sample (batched through the backbone together); ``valid``
    ``(N, 1, H, W)`` (or a list) marks where each warped map holds data
    (:func:`hydra_env.perception.warp.warp_mask`), ``None`` meaning everywhere. Returns a
    :class:`FusionOutput` with ``fused (B, in_channels, H, W)``.

    Constructor: ``in_channels`` and ``grid`` are the ego encoder's feature channels and grid
    (PointPillars: 64, 0.8 m cells); ``channels``, ``strides``, ``blocks`` give each scale's width,
    stride and number of residual blocks (scale 0 must have stride 1; its blocks are depthwise
    only); ``weighting`` picks HEAL's ``softmax(sigmoid(logit))``, ``softmax(logit)`` or ``max``
    (F-Cooper's per-cell maxout over agents; the confidence maps then only serve the loss);
    ``confidence_prior`` sets the confidence heads' initial foreground probability; ``residual``
    makes the output the ego's map plus the collaborators' correction (see the module docstring).
    """

    def __init__(
        self,
        in_channels: int,
        grid: BEVGrid,
        channels: Sequence[int] = (64, 64, 96),
        strides: Sequence[int] = (1, 2, 4),
        blocks: Sequence[int] = (0, 1, 1),
        weighting: Literal["sigmoid", "logit", "max"] = "sigmoid",
        confidence_prior: float = 0.1,
        residual: bool = False,
    ) -> None:
        check_pyramid(in_channels, grid, channels, strides, blocks, weighting, confidence_prior, residual)
        super().__init__()
        self.in_channels, self.grid, self.weighting, self.residual = in_channels, grid, weighting, residual
        self.channels, self.strides = tuple(channels), tuple(strides)
        cins, prev = (in_channels, *channels[:-1]), (1, *strides[:-1])
        self.stages = nn.ModuleList(
            PyramidStage(ci, co, s // p, b, pointwise=s > 1)
            for ci, co, s, p, b in zip(cins, channels, strides, prev, blocks)
        )
        self.confidence = nn.ModuleList(Conv1x1(c, 1) for c in channels)
        for head in self.confidence:
            nn.init.constant_(head.bias, -math.log((1.0 - confidence_prior) / confidence_prior))
        self.shrink = nn.ModuleList(Conv1x1(c, in_channels, bias=False) for c in channels)
        if residual:
            for conv in self.shrink:  # the correction starts at zero: the fused map is the ego's
                nn.init.zeros_(conv.weight)
            self.register_buffer("residual_scale", torch.ones(1, in_channels, 1, 1))
        else:
            self.shrink_norm = nn.BatchNorm2d(in_channels)

    @property
    def out_channels(self) -> int:
        return self.in_channels

    @torch.no_grad()
    def init_identity(self, features: torch.Tensor) -> None:
        """Start as the identity for a lone agent: fused map == its (non-negative) input map.

        Scale 0 is the input map itself, so the shrink's scale-0 slice becomes the identity, the
        coarser slices zero, and the output BN's affine map undoes its normalisation with the
        per-channel mean and std of ``features (N, C, H, W)`` (a batch of real encoder maps, which
        end in a ReLU). Then a head copied from the single-agent detector decodes the fused map
        exactly as the detector does, and joint training starts from the detector's accuracy
        instead of a random fused head. A residual fusion is the identity by construction; here it
        only sets its correction's per-channel scale to the maps' std (and zeroes the correction).
        """
        if features.ndim != 4 or features.shape[1] != self.in_channels:
            raise ValueError(f"init_identity: features must be (N, {self.in_channels}, H, W); got {tuple(features.shape)}")
        if self.residual:
            std = features.double().std(dim=(0, 2, 3), correction=0).clamp(min=1e-3)
            self.residual_scale.copy_(std.view(1, -1, 1, 1).to(self.residual_scale.dtype))
            for conv in self.shrink:
                conv.weight.zero_()
            return
        if self.stages[0].project is not None or len(self.stages[0].blocks):
            raise ValueError("init_identity: scale 0 must be the input map itself (no projection, no blocks)")
        eye = torch.eye(self.in_channels, dtype=self.shrink[0].weight.dtype)
        self.shrink[0].weight.copy_(eye.view(self.in_channels, self.in_channels, 1, 1))
        for conv in self.shrink[1:]:
            conv.weight.zero_()
        var, mean = torch.var_mean(features.double(), dim=(0, 2, 3), correction=0)
        bn = self.shrink_norm
        std = torch.sqrt(var + bn.eps)
        bn.weight.copy_(std)
        bn.bias.copy_(mean)
        bn.running_mean.copy_(mean)
        bn.running_var.copy_(var)

    def forward(
        self,
        features: torch.Tensor | Sequence[torch.Tensor],
        valid: torch.Tensor | Sequence[torch.Tensor | None] | None = None,
    ) -> FusionOutput:
        feats, masks = _as_samples(features, valid)
        counts = [len(f) for f in feats]
        for f, m in zip(feats, masks):
            self._check_sample(f, m)
        x = feats[0] if len(feats) == 1 else torch.cat(feats)
        pyramid = self.multiscale(x)
        logits = [head(p) for head, p in zip(self.confidence, pyramid)]
        fused = [self._fuse_scale(p, lg, masks, counts, s) for p, lg, s in zip(pyramid, logits, self.strides)]
        if self.residual:
            return FusionOutput(self._add_correction(x, pyramid, fused, counts), logits)
        return FusionOutput(self.decode(fused), logits)

    def _add_correction(self, x: torch.Tensor, pyramid: list[torch.Tensor], fused: list[torch.Tensor],
                        counts: list[int]) -> torch.Tensor:
        """Residual output ``relu(ego + scale * D(fused - ego's pyramid))`` per sample; a sample with
        one agent gets its map back unchanged (no arithmetic on it at all)."""
        first = torch.tensor([0, *counts[:-1]], device=x.device).cumsum(0)
        ego = x[first]
        multi = torch.tensor([c > 1 for c in counts], device=x.device)
        if not bool(multi.any()):
            return ego.clone()
        rows = first[multi]
        diffs = [f[multi] - p[rows] for f, p in zip(fused, pyramid)]
        correction = self._linear_decode(diffs).mul_(self.residual_scale)
        out = ego.clone()
        out[multi] = (ego[multi] + correction).relu_()
        return out

    def _linear_decode(self, fused: list[torch.Tensor]) -> torch.Tensor:
        """The top-down upsample + 1x1 shrink of :meth:`decode` without its BN and ReLU."""
        t = self.shrink[-1](fused[-1])
        for conv, f in zip(reversed(self.shrink[:-1]), reversed(fused[:-1])):
            t = conv(f).add_(F.interpolate(t, size=f.shape[-2:], mode="bilinear", align_corners=False))
        return t

    def multiscale(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Per-agent feature maps at every scale, ``[(N, channels[s], H / stride_s, W / stride_s)]``."""
        out = []
        for stage in self.stages:
            x = stage(x)
            out.append(x)
        return out

    def decode(self, fused: list[torch.Tensor]) -> torch.Tensor:
        """Upsample every fused scale to stride 1, concat, 1x1 shrink, BN, ReLU: ``(B, C_out, H, W)``.

        Computed top-down as ``t = W_s f_s + up(t)`` from the coarsest scale, with ``W_s`` the
        shrink's slice for scale ``s``: bilinear upsampling is linear per channel and commutes
        with a 1x1 conv, so this is the concat + shrink with scale ``s`` upsampled by successive
        bilinear steps, while only one ``C_out``-channel map is ever upsampled per step.
        """
        return self.shrink_norm(self._linear_decode(fused)).relu_()

    def agent_weights(self, logits: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
        """``(N, 1, h, w)`` per-pixel fusion weights of one sample's agents at one scale."""
        scores = torch.sigmoid(logits) if self.weighting == "sigmoid" else logits
        return masked_agent_softmax(scores, valid)

    def _fuse_scale(self, x: torch.Tensor, logits: torch.Tensor, masks: list[torch.Tensor | None],
                    counts: list[int], stride: int) -> torch.Tensor:
        """Weighted sum over each sample's agents at one scale: ``(B, C_s, h, w)``."""
        out = []
        for xb, lb, m in zip(x.split(counts), logits.split(counts), masks):
            if len(xb) == 1 and m is None:  # ego alone: weight 1 everywhere
                out.append(xb)
                continue
            mb = None if m is None else m.to(xb.dtype)
            if mb is not None and stride > 1:
                mb = F.max_pool2d(mb, stride)  # a coarse cell is valid if any of its cells is
            if self.weighting == "max":  # features are >= 0 (ReLU), invalid cells read 0
                out.append((xb if mb is None else xb * mb).amax(dim=0, keepdim=True))
                continue
            out.append(weighted_agent_sum(xb, self.agent_weights(lb, mb)))
        return out[0] if len(out) == 1 else torch.cat(out)

    def _check_sample(self, f: torch.Tensor, m: torch.Tensor | None) -> None:
        expect = (self.in_channels, self.grid.ny, self.grid.nx)
        if f.ndim != 4 or len(f) < 1 or tuple(f.shape[1:]) != expect:
            raise ValueError(f"PyramidFusion: features must be (N >= 1, {', '.join(map(str, expect))}); "
                             f"got {tuple(f.shape)}")
        if m is not None and tuple(m.shape) != (len(f), 1, *expect[1:]):
            raise ValueError(f"PyramidFusion: valid must be ({len(f)}, 1, {expect[1]}, {expect[2]}); "
                             f"got {tuple(m.shape)}")


def _as_samples(
    features: torch.Tensor | Sequence[torch.Tensor],
    valid: torch.Tensor | Sequence[torch.Tensor | None] | None,
) -> tuple[list[torch.Tensor], list[torch.Tensor | None]]:
    """Normalise one sample or a list of samples to parallel lists of features and masks."""
    if isinstance(features, torch.Tensor):
        if valid is not None and not isinstance(valid, torch.Tensor):
            raise TypeError("PyramidFusion: a single features tensor takes a single valid tensor (or None)")
        return [features], [valid]
    feats = list(features)
    masks: list[torch.Tensor | None] = [None] * len(feats) if valid is None else list(valid)  # type: ignore[arg-type]
    if not feats or len(masks) != len(feats):
        raise ValueError(f"PyramidFusion: {len(feats)} samples of features but {len(masks)} of valid masks")
    return feats, masks


def _int_list(name: str, value: Any, low: int, high: int, bound: str) -> list[int]:
    """``value`` as a list of ints in ``[low, high]`` (a list or tuple of 1 to
    :data:`MAX_FUSION_SCALES` ints, no bools); else ``ValueError`` naming ``name``, the value and the bound."""
    if not isinstance(value, (list, tuple)) or not 1 <= len(value) <= MAX_FUSION_SCALES:
        raise ValueError(f"PyramidFusion: {name} must be a list of 1 to {MAX_FUSION_SCALES} ints, one per scale (the "
                         f"bound hydra_env.perception.fusion.MAX_FUSION_SCALES); got {show(value, 80)}")
    for i, v in enumerate(value):
        if not is_int(v) or not low <= v <= high:
            raise ValueError(f"PyramidFusion: {name}[{i}] must be an int in [{low}, {high}]"
                             f"{f' (the bound hydra_env.perception.fusion.{bound})' if bound else ''}; got {show(v, 80)}")
    return [int(v) for v in value]


def pyramid_parameters(in_channels: int, channels: Sequence[int], strides: Sequence[int], blocks: Sequence[int],
                       residual: bool = False) -> int:
    """The number of parameters of ``PyramidFusion(in_channels, grid, channels, strides, blocks,
    residual=residual)``, counted from the options alone (nothing is built): per scale an optional
    1x1 projection, its blocks (a depthwise 3x3, plus a 1x1 beyond stride 1), a 1x1 confidence head
    and the 1x1 shrink slice; the output BN unless ``residual``."""
    total, cin = 0, in_channels
    for c, s, b in zip(channels, strides, blocks):
        project = cin * c + c if cin != c else 0
        block = 10 * c + (c * c + c if s > 1 else 0)
        total += project + b * block + (c + 1) + c * in_channels
        cin = c
    return total + (0 if residual else 2 * in_channels)


def check_pyramid(in_channels: Any, grid: BEVGrid, channels: Any = (64, 64, 96), strides: Any = (1, 2, 4),
                  blocks: Any = (0, 1, 1), weighting: Any = "sigmoid", confidence_prior: Any = 0.1,
                  residual: Any = False) -> None:
    """Raise on a pyramid configuration that is inconsistent or too large, from the options alone
    (what :class:`PyramidFusion` checks before it builds a module, so that options read from an
    untrusted zoo card cannot allocate first): ints within :data:`MAX_FUSION_CHANNELS`,
    :data:`MAX_FUSION_BLOCKS` and :data:`MAX_FUSION_SCALES`, at most :data:`MAX_FUSION_PARAMETERS`
    parameters in all; ``ValueError`` naming the option, the value and the bound (``TypeError`` for
    a ``residual`` that is not a bool)."""
    if not is_int(in_channels) or not 1 <= in_channels <= MAX_FUSION_CHANNELS:
        raise ValueError(f"PyramidFusion: in_channels must be an int in [1, {MAX_FUSION_CHANNELS}] (the bound "
                         f"hydra_env.perception.fusion.MAX_FUSION_CHANNELS); got {show(in_channels, 80)}")
    channels = _int_list("channels", channels, 1, MAX_FUSION_CHANNELS, "MAX_FUSION_CHANNELS")
    blocks = _int_list("blocks", blocks, 0, MAX_FUSION_BLOCKS, "MAX_FUSION_BLOCKS")
    strides = _int_list("strides", strides, 1, max(grid.nx, grid.ny), "")
    if not (len(channels) == len(strides) == len(blocks)):
        raise ValueError(f"PyramidFusion: channels {channels}, strides {strides}, blocks {blocks} "
                         "must have one entry per scale")
    steps = list(zip(strides, strides[1:]))
    if strides[0] != 1 or any(b % a or b <= a for a, b in steps):
        raise ValueError(f"PyramidFusion: strides must start at 1 and each divide the next; got {strides}")
    for s in strides:
        grid.downsample(s)  # raises if the stride does not divide the grid
    if not isinstance(weighting, str) or weighting not in ("sigmoid", "logit", "max"):
        raise ValueError(f"PyramidFusion: weighting must be 'sigmoid', 'logit' or 'max'; got {show(weighting, 80)}")
    if not (is_finite_real(confidence_prior) and 0 < confidence_prior < 1):
        raise ValueError(f"PyramidFusion: confidence_prior must be a number in (0, 1); got {show(confidence_prior, 80)}")
    if not isinstance(residual, bool):
        raise TypeError(f"PyramidFusion: residual must be a bool; got {show(residual, 80)}")
    n = pyramid_parameters(in_channels, channels, strides, blocks, residual)
    if n > MAX_FUSION_PARAMETERS:
        raise ValueError(f"PyramidFusion: channels {channels}, blocks {blocks} make {n} parameters: at most "
                         f"{MAX_FUSION_PARAMETERS} (the bound hydra_env.perception.fusion.MAX_FUSION_PARAMETERS)")


def foreground_loss(
    logits_per_scale: Sequence[torch.Tensor],
    targets: torch.Tensor,
    scale_weights: Sequence[float] = SCALE_WEIGHTS,
    alpha: float = 0.25,
    gamma: float = 2.0,
) -> torch.Tensor:
    """HEAL's occupancy loss on the confidence logits.

    ``targets (N, 1, H, W)`` are binary foreground maps at stride 1 (one per agent, in the ego
    frame); at a scale of stride ``k`` they are max-pooled by ``k`` (a coarse cell is foreground if
    any fine cell is). Per scale: sigmoid focal loss summed over pixels, divided by the agent's
    number of positives (at least 1), averaged over agents, times the scale's weight; summed.
    """
    if len(logits_per_scale) > len(scale_weights):
        raise ValueError(f"foreground_loss: {len(logits_per_scale)} scales but {len(scale_weights)} weights")
    if targets.ndim != 4 or targets.shape[1] != 1:
        raise ValueError(f"foreground_loss: targets must be (N, 1, H, W); got {tuple(targets.shape)}")
    total = targets.new_zeros(())
    for logits, weight in zip(logits_per_scale, scale_weights):
        t = _pool_targets(targets.to(logits.dtype), logits.shape)
        per_pixel = sigmoid_focal_loss(logits, t, alpha, gamma)
        per_agent = per_pixel.flatten(1).sum(1) / t.flatten(1).sum(1).clamp(min=1.0)
        total = total + weight * per_agent.mean()
    return total


def sigmoid_focal_loss(
    logits: torch.Tensor, targets: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0
) -> torch.Tensor:
    """Elementwise focal loss ``alpha_t (1 - p_t)^gamma BCE`` (Lin et al.), numerically stable."""
    p = torch.sigmoid(logits)
    bce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = targets * p + (1.0 - targets) * (1.0 - p)
    alpha_t = targets * alpha + (1.0 - targets) * (1.0 - alpha)
    return alpha_t * (1.0 - p_t).pow(gamma) * bce


def _pool_targets(targets: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    """Max-pool stride-1 targets to the spatial size of ``shape`` (N, 1, h, w)."""
    if targets.shape[0] != shape[0]:
        raise ValueError(f"foreground_loss: {targets.shape[0]} target maps for {shape[0]} agents")
    h, w = targets.shape[-2:]
    k = h // shape[-2]
    if k < 1 or h != k * shape[-2] or w != k * shape[-1]:
        raise ValueError(f"foreground_loss: targets {h}x{w} are not a whole multiple of logits {shape[-2]}x{shape[-1]}")
    return targets if k == 1 else F.max_pool2d(targets, k)
