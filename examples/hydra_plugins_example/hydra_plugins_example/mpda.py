"""``mpda``: MPDA (Xu et al., ICRA 2023, "Bridging the Domain Gap for Multi-Agent Perception") as a
fusion-operator plug-in (entry point ``hydra_env.fusion``: ``mpda``), scaled down to the env's maps.

MPDA's answer to heterogeneous collaborators is to make their features *look like the ego's* before
fusing them. Its parts, as built here on the ego ``pp-d0-s0`` (64 channels, 120 x 120 at 0.8 m):

1. **Learnable feature resizer** (:class:`FeatureResizer`): one residual conv block per received
   map, shared by all collaborators, ``relu(x + W2 relu(conv3x3(relu(W1 x))))`` (64 -> 32 -> 32 ->
   64, last layer zero-initialised so it starts as the identity). The env has already resampled
   the map onto the ego's grid and padded or cut its channels (``hydra_env.perception.adapt``,
   metadata-blind); the resizer learns what that naive adaptation cannot: the channel semantics.
   It runs in the sender's frame, before warping.
2. **Warp** into the ego frame with the reported pose (:func:`hydra_env.perception.warp.warp_to_ego`)
   and its validity mask (:func:`~hydra_env.perception.warp.warp_mask`).
3. **Cross-domain transformer** (:class:`CrossAgentAttention`): per BEV cell, the ego's feature is
   the query and every agent's (the ego's and each valid collaborator's) the keys and values (4
   heads of 8 channels, pre-norm per cell, a learned ego / collaborator embedding on the keys), then
   a per-cell feed-forward layer, both residual on the ego's map. Invalid cells (outside a
   collaborator's range after warping) get attention weight exactly zero. "Sparse" here means what
   is computed, not a learned top-k: the update applies only at the cells at least one collaborator
   covers; everywhere else the fused map *is* the ego's map. (MPDA's top-k selection by the ego's
   head confidence is left out on purpose: before alignment that confidence is uninformative on an
   X_P map, and the cells collaborators add are those where the ego sees nothing.)
4. **Domain classifier behind a gradient-reversal layer** (:class:`DomainClassifier`, training
   only): per cell, ego map (label 0) vs resized collaborator map (label 1); the reversed gradient
   pushes the resizer to make collaborators' features indistinguishable from the ego's. ``fuse``
   never runs it (it ships with the weights, so a run can be continued).
5. **Decoding by the ego's frozen pieces**: the fused map goes alone through the ego's shipped
   collaborative path (``CollaborativeModel.fused_outputs``: its pyramid fusion net and fused head,
   frozen, BN statistics kept) and ``decode_head``; no new head.

Invariants (``tests/test_example_plugins.py``): with no collaborator, or with collaborators whose
warped maps cover no ego cell, ``fuse`` returns exactly what the ego's shipped model returns for
the ego alone (``CollaborativeModel.fuse(ego, [], ...)``), since the fused map is then the ego's
map bit for bit. The trainable parameters (resizer, attention, classifier) are about 33 k (130 KB).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hydra_env.core.detections import Detections
from hydra_env.perception.collaborative import CollaborativeModel
from hydra_env.perception.fusion import Conv1x1, masked_agent_softmax
from hydra_env.perception.head import decode_head
from hydra_env.perception.protocols import check_fuse_inputs
from hydra_env.perception.types import ModelInfo
from hydra_env.perception.warp import warp_mask, warp_to_ego

__all__ = ["EGO", "MPDA", "MPDA_OPTIONS", "NAME", "CrossAgentAttention", "DomainClassifier", "FeatureResizer",
           "GradientReversal", "grad_reverse", "make_mpda"]

NAME = "mpda"
"""Its name: the entry point's and the card's."""
EGO = "pp-d0-s0"
"""The zoo model whose collaborative path it fuses for (its card is the operator's ``info``)."""
MPDA_OPTIONS: dict[str, int] = {"resizer_hidden": 32, "attention_dim": 32, "heads": 4, "ffn_hidden": 64,
                                "classifier_hidden": 32}
"""Widths of the shipped MPDA."""


class GradientReversal(torch.autograd.Function):
    """Identity forward; the gradient times ``-coeff`` backward (Ganin & Lempitsky's GRL)."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, coeff: float) -> torch.Tensor:  # noqa: ANN401
        ctx.coeff = coeff
        return x.view_as(x)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None]:  # noqa: ANN401
        return -ctx.coeff * grad, None


def grad_reverse(x: torch.Tensor, coeff: float = 1.0) -> torch.Tensor:
    """``x`` through a :class:`GradientReversal` layer."""
    return GradientReversal.apply(x, coeff)


def _he(conv: nn.Conv2d, zero: bool = False) -> nn.Conv2d:
    if zero:
        nn.init.zeros_(conv.weight)
    else:
        nn.init.kaiming_normal_(conv.weight, mode="fan_in", nonlinearity="relu")
    if conv.bias is not None:
        nn.init.zeros_(conv.bias)
    return conv


class FeatureResizer(nn.Module):
    """``relu(x + W2 relu(conv3x3(relu(W1 x))))`` on ``(N, C, H, W)``; the identity at initialisation
    on non-negative maps (W2 is zero). No normalisation: a map's output never depends on the batch."""

    def __init__(self, channels: int, hidden: int) -> None:
        super().__init__()
        self.reduce = _he(Conv1x1(channels, hidden))
        self.spatial = _he(nn.Conv2d(hidden, hidden, 3, padding=1))
        self.expand = _he(Conv1x1(hidden, channels), zero=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.spatial(self.reduce(x).relu()).relu()
        return (x + self.expand(y)).relu()


def _cell_norm(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """LayerNorm over the channels of each cell of ``(N, C, H, W)`` (per cell and per map: batch-independent;
    channels-last for the reduction, 2.4x faster on CPU than reducing NCHW's strided channel axis)."""
    return F.layer_norm(x.permute(0, 2, 3, 1), (x.shape[1],), weight, bias, eps).permute(0, 3, 1, 2).contiguous()


class CrossAgentAttention(nn.Module):
    """Per-cell multi-head attention of the ego (query) over every agent (keys, values), + a per-cell
    feed-forward layer, both residual on the ego's map and applied only at covered cells."""

    def __init__(self, channels: int, dim: int, heads: int, ffn_hidden: int) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"CrossAgentAttention: dim {dim} is not a multiple of heads {heads}")
        self.dim, self.heads = dim, heads
        self.norm_weight = nn.Parameter(torch.ones(channels))
        self.norm_bias = nn.Parameter(torch.zeros(channels))
        self.query = Conv1x1(channels, dim)
        self.key_value = Conv1x1(channels, 2 * dim)
        self.agent_embedding = nn.Parameter(torch.zeros(2, dim))  # row 0: the ego, row 1: a collaborator
        self.out = _he(Conv1x1(dim, channels), zero=True)
        self.ffn_norm_weight = nn.Parameter(torch.ones(channels))
        self.ffn_norm_bias = nn.Parameter(torch.zeros(channels))
        self.ffn = nn.Sequential(_he(Conv1x1(channels, ffn_hidden)), nn.ReLU(),
                                 _he(Conv1x1(ffn_hidden, channels), zero=True))

    def forward(self, ego: torch.Tensor, others: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """``ego (1, C, H, W)``, ``others (K, C, H, W)`` warped into the ego frame, ``valid (K, 1, H, W)``
        -> the fused map ``(1, C, H, W)``: the ego's map where no collaborator is valid, bit for bit."""
        agents = torch.cat([ego, others])
        normed = _cell_norm(agents, self.norm_weight, self.norm_bias)
        h, d = self.heads, self.dim // self.heads
        n, _, ny, nx = agents.shape
        q = self.query(normed[:1]).view(1, h, d, ny, nx)
        k, v = self.key_value(normed).split(self.dim, dim=1)
        embedding = torch.cat([self.agent_embedding[:1], self.agent_embedding[1:].expand(n - 1, -1)])
        k = k.reshape(n, h, d, ny, nx) + embedding.view(n, h, d, 1, 1)
        v = v.reshape(n, h, d, ny, nx)
        scores = (q * k).sum(dim=2) / math.sqrt(d)  # (N, heads, H, W)
        mask = torch.cat([torch.ones_like(valid[:1]), valid])  # the ego is valid everywhere
        weights = masked_agent_softmax(scores, mask)
        attended = (weights.unsqueeze(2) * v).sum(dim=0).view(1, self.dim, ny, nx)
        x = ego + self.out(attended)
        x = x + self.ffn(_cell_norm(x, self.ffn_norm_weight, self.ffn_norm_bias))
        covered = valid.amax(dim=0, keepdim=True) > 0
        return torch.where(covered, x.relu(), ego)


class DomainClassifier(nn.Module):
    """Per-cell logit that a map is a collaborator's (1) rather than the ego's encoder's (0); put a
    :func:`grad_reverse` before it in training."""

    def __init__(self, channels: int, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(_he(Conv1x1(channels, hidden)), nn.ReLU(), Conv1x1(hidden, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class MPDA(nn.Module):
    """MPDA on the ego's frozen collaborative model ``ego`` (module docstring). ``info`` is the ego's card."""

    def __init__(self, ego: CollaborativeModel, resizer_hidden: int = 32, attention_dim: int = 32, heads: int = 4,
                 ffn_hidden: int = 64, classifier_hidden: int = 32) -> None:
        super().__init__()
        channels = ego.info.feature_channels
        self.ego = ego
        self.ego.requires_grad_(False)
        self.resizer = FeatureResizer(channels, resizer_hidden)
        self.attention = CrossAgentAttention(channels, attention_dim, heads, ffn_hidden)
        self.discriminator = DomainClassifier(channels, classifier_hidden)

    TRAINABLE = ("resizer", "attention", "discriminator")
    """Its own parts (the ``ego.*`` weights are the zoo's and stay frozen)."""

    @property
    def info(self) -> ModelInfo:
        return self.ego.info

    @property
    def detector(self) -> Any:  # noqa: ANN401 - the ego's Detector (what evaluations decode the ego alone with)
        return self.ego.detector

    def trainable(self) -> nn.ModuleDict:
        """MPDA's own modules, keyed as in its state dict (what its weights file holds)."""
        return nn.ModuleDict({k: getattr(self, k) for k in self.TRAINABLE})

    def train(self, mode: bool = True) -> MPDA:
        super().train(mode)
        self.ego.eval()  # frozen: its BatchNorms keep the zoo model's statistics
        return self

    def fused_maps(self, features: Sequence[torch.Tensor], rel_poses: Sequence[np.ndarray]
                   ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Training path: per sample ``features (N, C, H, W)`` (ego first, collaborators' maps on the
        ego's grid in their own frames) and ``rel_poses (N - 1, 3)`` -> fused maps ``(B, C, H, W)`` and,
        per sample, the resized collaborator maps ``(N - 1, C, H, W)`` (what the domain classifier sees)."""
        grid = self.info.feature_grid
        fused, resized = [], []
        for f, poses in zip(features, rel_poses):
            ego = f[:1]
            if len(f) == 1:
                fused.append(ego)
                resized.append(f[1:])
                continue
            r = self.resizer(f[1:])
            warped = warp_to_ego(r, grid, poses)
            valid = warp_mask(grid, poses, dtype=f.dtype, device=f.device)
            fused.append(self.attention(ego, warped, valid))
            resized.append(r)
        return torch.cat(fused), resized

    def decode_outputs(self, fused: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Head outputs ``(B, 12, H, W)`` and the frozen pyramid's confidence logits of fused maps
        ``(B, C, H, W)``, each alone through the ego's frozen collaborative path."""
        return self.ego.fused_outputs([fused[i : i + 1] for i in range(len(fused))], [np.zeros((0, 3))] * len(fused))

    @torch.no_grad()
    def fuse(self, ego_features: torch.Tensor, collaborator_features: Sequence[torch.Tensor],
             rel_poses: np.ndarray | Sequence[Sequence[float]], score_threshold: float = 0.1) -> Detections:
        """Boxes in the ego frame from the ego's map and the collaborators' maps (``(C, H, W)`` each, on
        the ego's grid and channels: the env adapts them) placed with ``rel_poses (K, 3)``."""
        self.eval()
        poses = check_fuse_inputs("mpda.fuse", self.info, ego_features, collaborator_features, rel_poses)
        device = self.ego.detector.device
        stack = torch.stack([m.to(device=device, dtype=torch.float32) for m in (ego_features, *collaborator_features)])
        fused, _ = self.fused_maps([stack], [poses])
        outputs, _ = self.decode_outputs(fused)
        return decode_head(outputs[0], self.info.feature_grid, score_threshold)


def build_mpda(ego: CollaborativeModel | None = None, options: dict[str, int] | None = None,
               seed: int = 0) -> MPDA:
    """A freshly initialised MPDA (its own weights seeded by ``seed``) on the ego's shipped model."""
    from hydra_env.perception import zoo

    ego = ego if ego is not None else zoo.load_collaborative(EGO)
    torch.manual_seed(seed)
    return MPDA(ego, **(options or MPDA_OPTIONS))


def make_mpda(device: str = "cpu", root: str | os.PathLike[str] | None = None) -> MPDA:
    """The shipped MPDA on ``device``, in eval mode (the entry point's factory). ``root``: a folder of
    retrained weights (``train.py --weights-dir``) instead of the shipped ones. The card must be for
    the ego it loads (its ``info``) and these widths, else a ``WeightsError`` names the file."""
    from hydra_plugins_example.weights import WeightsError, card_path, load_into, load_weights

    card, tensors = load_weights(NAME, root)
    if not isinstance(card["options"], dict) or set(card["options"]) != set(MPDA_OPTIONS) \
            or not all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 1024 for v in card["options"].values()):
        raise WeightsError(f"card of {NAME!r} has options {card['options']!r}, not the widths {sorted(MPDA_OPTIONS)} "
                           f"(ints in [1, 1024]): {card_path(NAME, root)}")
    from hydra_env.perception import zoo

    ego_sha = zoo.card(EGO).weights_sha256
    trained_on = card["training"].get("ego_weights_sha256") if isinstance(card["training"], dict) else None
    if trained_on != ego_sha:
        raise WeightsError(f"card of {NAME!r} was trained against the ego {EGO!r} of weights sha256 {trained_on}, but "
                           f"the zoo's has {ego_sha} (retrain: python -m hydra_plugins_example.train mpda): "
                           f"{card_path(NAME, root)}")
    model = build_mpda(zoo.load_collaborative(EGO), options=card["options"])
    if card["info"] != model.info.to_json():
        raise WeightsError(f"card of {NAME!r} was trained for another ego ({card['info']!r:.80}) than the "
                           f"installed {EGO!r}: {card_path(NAME, root)}")
    load_into(model.trainable(), tensors, NAME, root)
    return model.to(torch.device(device)).eval()
