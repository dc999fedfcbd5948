"""NAVSIM's ego-status MLP baseline: the current ego status (velocity, acceleration, driving command) through
an MLP to the 8 future poses, trained with an L1 loss on the same data as DiffVLA. It sees no scene at all,
which is the point: it measures how far ego status alone gets."""

from __future__ import annotations

import torch
from simdrive.agents.diffvla.config import EGO_STATUS_DIM, PLAN_POSES
from torch import nn

CURRENT_STATUS = slice(EGO_STATUS_DIM - 8, EGO_STATUS_DIM)  # the last frame of `ego_status`: v (2), a (2), command (4)


class EgoStatusMLP(nn.Module):
    def __init__(self, hidden: int = 512):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(8, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, PLAN_POSES * 3))

    def forward(self, ego_status: torch.Tensor) -> torch.Tensor:
        """(B, 32) ego status -> (B, 8, 3) poses."""
        return self.net(ego_status[:, CURRENT_STATUS]).view(-1, PLAN_POSES, 3)

    def loss(self, ego_status: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.l1_loss(self(ego_status), target)
