"""A router network shared by its slots: one set of weights routes every collaborator.

The default router (``policy="mlp"``) is SB3's ``MultiInputActorCriticPolicy``: one MLP over the
flattened observation, so each slot position has weights of its own. A liar who arrives in slot 3
teaches nothing about a liar in slot 0, and each position sees a quarter of the data. The
``"slot_shared"`` network (parameter sharing, as in Terry et al.'s *Revisiting Parameter Sharing
in Multi-Agent Deep RL*; the layers are DeepSets, Zaheer et al. 2017) applies the same layers to
every slot's row instead:

- a slot's row is its columns (``slots[k]``), its presence, its route sizes (``route_kbit[k]``,
  when observed) and its part of the route mask, followed by what every slot shares: the ego's
  columns and the alignment mask (:class:`SlotInputs`);
- each hidden layer maps ``[h_k, mean_j h_j]`` to the next width, the mean over the occupied slots
  (over all rows when none is), so a slot's route can depend on the others';
- slot ``k``'s route logits are one shared linear map of its last ``h_k``; the ego's alignment
  logits and the value come from the pooled mean (the critic has layers of its own).

The network is equivariant: permuting the occupied slots permutes their routes' probabilities and
leaves the alignment's and the value unchanged (``tests/test_slot_policy.py``). Its action and
observation spaces are the default router's, so PPO, the vector envs, checkpoints and play are
unchanged; a card records ``"policy": "slot_shared"``.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.policies import MultiInputActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from hydra_env import Alignment

__all__ = ["SlotActionHead", "SlotInputs", "SlotSharedLayers", "SlotSharedPolicy"]


def _row_layout(space: spaces.Dict) -> tuple[int, int, int, bool]:
    """``(slots, routes, row width, route sizes observed)`` of a router observation space."""
    slots, columns = space["slots"].shape
    alignments = len(Alignment)
    routes, extra = divmod(space["action_mask"].n - alignments, slots)
    if extra or routes < 1:
        raise ValueError(f"SlotInputs: action_mask of {space['action_mask'].n} entries is not {slots} slots' routes "
                         f"plus {alignments} alignments")
    kbit = "route_kbit" in space.spaces
    width = columns + 1 + routes * (2 if kbit else 1) + space["ego"].shape[0] + alignments
    return slots, routes, width, kbit


class SlotInputs(BaseFeaturesExtractor):
    """The observation as one row per slot, flattened to ``(B, slots * width)`` (SB3 wants a flat
    feature vector; :class:`SlotSharedLayers` reshapes it back). No parameters."""

    def __init__(self, observation_space: spaces.Dict) -> None:
        slots, routes, width, kbit = _row_layout(observation_space)
        super().__init__(observation_space, features_dim=slots * width)
        self.slots, self.routes, self.width, self.kbit = slots, routes, width, kbit
        self.present_column = observation_space["slots"].shape[1]

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        table = observations["slots"]
        batch, slots, routes = table.shape[0], self.slots, self.routes
        mask = observations["action_mask"]
        parts = [table, observations["present"].reshape(batch, slots, 1)]
        if self.kbit:
            parts.append(observations["route_kbit"])
        parts.append(mask[:, :slots * routes].reshape(batch, slots, routes))
        shared = torch.cat([observations["ego"], mask[:, slots * routes:]], dim=1)
        parts.append(shared.unsqueeze(1).expand(batch, slots, shared.shape[1]))
        return torch.cat(parts, dim=2).reshape(batch, slots * self.width)


def _pool_weights(present: torch.Tensor) -> torch.Tensor:
    """``(B, S, 1)`` weights of the mean over slots: the occupied ones, or all when none is."""
    none = present.sum(dim=1, keepdim=True) == 0
    weights = torch.where(none, torch.ones_like(present), present)
    return (weights / weights.sum(dim=1, keepdim=True)).unsqueeze(-1)


class _DeepSet(nn.Module):
    """Layers ``h <- act(W [h_k, mean_j h_j] + b)`` shared by the slots; returns the per-slot and pooled last layer."""

    def __init__(self, width: int, net_arch: list[int], activation_fn: type[nn.Module]) -> None:
        super().__init__()
        sizes = [width, *net_arch]
        self.layers = nn.ModuleList(nn.Linear(2 * a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        self.act = activation_fn()

    def forward(self, rows: torch.Tensor, weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = rows
        for layer in self.layers:
            pooled = (h * weights).sum(dim=1, keepdim=True).expand_as(h)
            h = self.act(layer(torch.cat([h, pooled], dim=2)))
        return h, (h * weights).sum(dim=1)


class SlotSharedLayers(nn.Module):
    """SB3's ``mlp_extractor`` for :class:`SlotSharedPolicy`: actor latent ``(B, slots * H + H)``
    (every slot's last layer, then the pooled one), critic latent ``(B, H)`` (pooled)."""

    def __init__(self, slots: int, width: int, present_column: int, net_arch: list[int],
                 activation_fn: type[nn.Module]) -> None:
        super().__init__()
        if not net_arch:
            raise ValueError("SlotSharedPolicy: net_arch needs at least one layer")
        self.slots, self.width, self.present_column = slots, width, present_column
        self.hidden = net_arch[-1]
        self.latent_dim_pi = slots * self.hidden + self.hidden
        self.latent_dim_vf = self.hidden
        self.policy_net = _DeepSet(width, net_arch, activation_fn)
        self.value_net = _DeepSet(width, net_arch, activation_fn)

    def _rows(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        rows = features.reshape(features.shape[0], self.slots, self.width)
        return rows, _pool_weights(rows[:, :, self.present_column])

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        rows = self._rows(features)  # once for both heads (PPO's training pass asks for both)
        return self._actor(*rows), self.value_net(*rows)[1]

    def forward_actor(self, features: torch.Tensor) -> torch.Tensor:
        return self._actor(*self._rows(features))

    def forward_critic(self, features: torch.Tensor) -> torch.Tensor:
        return self.value_net(*self._rows(features))[1]

    def _actor(self, rows: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        per_slot, pooled = self.policy_net(rows, weights)
        return torch.cat([per_slot.reshape(len(per_slot), -1), pooled], dim=1)


class SlotActionHead(nn.Module):
    """Logits ``(B, slots * routes + alignments)``: one linear map of each slot's latent to its routes,
    and one of the pooled latent to the alignments (the order of SB3's ``MultiDiscrete`` split)."""

    def __init__(self, slots: int, hidden: int, routes: int, alignments: int) -> None:
        super().__init__()
        self.slots, self.hidden = slots, hidden
        self.route = nn.Linear(hidden, routes)
        self.alignment = nn.Linear(hidden, alignments)

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        per_slot = latent[:, :self.slots * self.hidden].reshape(len(latent), self.slots, self.hidden)
        routes = self.route(per_slot).reshape(len(latent), -1)
        return torch.cat([routes, self.alignment(latent[:, self.slots * self.hidden:])], dim=1)


class SlotSharedPolicy(MultiInputActorCriticPolicy):
    """SB3 actor-critic whose layers every slot shares (module docstring); the router's spaces only."""

    def __init__(self, observation_space: spaces.Dict, action_space: spaces.MultiDiscrete, lr_schedule: Any,
                 **kwargs: Any) -> None:
        slots, routes, _, _ = _row_layout(observation_space)
        want = np.r_[np.full(slots, routes), len(Alignment)]
        if not isinstance(action_space, spaces.MultiDiscrete) or not np.array_equal(action_space.nvec, want):
            raise ValueError(f"SlotSharedPolicy: the action space must be MultiDiscrete({want.tolist()}) for "
                             f"{slots} slots of {routes} routes; got {action_space}")
        arch = kwargs.get("net_arch")
        if isinstance(arch, dict) and list(arch.get("pi", ())) != list(arch.get("vf", ())):
            raise ValueError(f"SlotSharedPolicy: the actor's and the critic's layers must be alike; got net_arch {arch}")
        kwargs.setdefault("features_extractor_class", SlotInputs)
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    def _build_mlp_extractor(self) -> None:
        inputs = self.features_extractor
        arch = self.net_arch["pi"] if isinstance(self.net_arch, dict) else self.net_arch
        self.mlp_extractor = SlotSharedLayers(inputs.slots, inputs.width, inputs.present_column, list(arch),
                                              self.activation_fn)

    def _build(self, lr_schedule: Any) -> None:
        super()._build(lr_schedule)  # SB3's head (one linear map of the whole latent) is replaced:
        inputs = self.features_extractor
        self.action_net = SlotActionHead(inputs.slots, self.mlp_extractor.hidden, inputs.routes, len(Alignment))
        if self.ortho_init:
            self.action_net.apply(partial(self.init_weights, gain=0.01))
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

