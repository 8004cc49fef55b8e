"""RandLALoc's point backbone ("Deep LiDAR Localization With Spatio-Temporal Constraints", its local
feature aggregation, after RandLA-Net): the APR's other point branch.

Each level runs a dilated residual block on every point of the level before and then keeps a random share of
them:
- local spatial encoding (LocSE, eq. 1): for each point p_i and each of its K nearest neighbours p_k,
  r = MLP(p_i, p_k, p_i - p_k, |p_i - p_k|), joined to the neighbour's features;
- attentive pooling (eqs. 2-3): a shared linear layer scores each of the K joined features per channel, a
  softmax over the neighbours turns the scores into weights, and the weighted sum is the point's new feature;
- the residual block stacks three LocSE + attentive pooling units (the paper's choice), the spatial encoding
  computed once and re-projected for each, with a shortcut from the block's input;
- random sampling keeps `points / decimation` of the points, each with the largest feature among its
  neighbours (RandLA-Net's pooling on the way down).

Which points are kept and which are neighbours depends only on indices and distances: `randla_groups` finds
them once, outside the network, like `lidarplace.models.apr.sample_groups` does for PointNet++, and training
reuses them for every augmented copy of a cached frame.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn

UNITS = 3  # LocSE + attentive pooling units per residual block (RandLALoc)


def randla_groups(xyz: np.ndarray, levels: tuple, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per level (neighbours, width, decimation): the indices of the points it keeps among those of the level
    before (S,), drawn at random, and every point's K nearest neighbours among them, itself first (N, K)."""
    rng = np.random.default_rng(seed)
    groups, points = [], np.asarray(xyz, np.float64)
    for neighbours, _, decimation in levels:
        count = min(neighbours, len(points))
        _, nearest = cKDTree(points).query(points, k=count)
        nearest = nearest.reshape(len(points), count)
        if count < neighbours:  # a cloud of fewer points than neighbours: repeat the nearest
            nearest = np.hstack([nearest, np.repeat(nearest[:, :1], neighbours - count, axis=1)])
        kept = np.sort(rng.permutation(len(points))[:max(1, len(points) // decimation)])
        groups.append((kept, nearest))
        points = points[kept]
    return groups


def _mlp(channels_in: int, channels_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(channels_in, channels_out), nn.LayerNorm(channels_out), nn.LeakyReLU(0.2))


class AttentivePooling(nn.Module):
    def __init__(self, channels: int, out_channels: int):
        super().__init__()
        self.score = nn.Linear(channels, channels, bias=False)
        self.out = _mlp(channels, out_channels)

    def forward(self, joined: torch.Tensor) -> torch.Tensor:
        """(B, N, K, C) joined features -> (B, N, out)."""
        weights = torch.softmax(self.score(joined), dim=2)
        return self.out((weights * joined).sum(dim=2))


class RandLALevel(nn.Module):
    """One dilated residual block on all points of the level before, then random sampling with max-pooling."""

    def __init__(self, in_channels: int, width: int):
        super().__init__()
        half = max(1, width // 2)
        self.encode = _mlp(10, half)  # p_i, p_k, p_i - p_k, |p_i - p_k|
        self.reproject = nn.ModuleList(_mlp(half, half) for _ in range(UNITS - 1))
        self.enter = _mlp(max(in_channels, 1), half)
        self.units = nn.ModuleList(AttentivePooling(2 * half, half if unit < UNITS - 1 else width)
                                   for unit in range(UNITS))
        self.shortcut = nn.Linear(max(in_channels, 1), width)
        self.activation = nn.LeakyReLU(0.2)

    def forward(self, xyz: torch.Tensor, features: torch.Tensor | None, kept: torch.Tensor,
                neighbours: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N, 3) points, (B, N, C) features or None, (B, S) kept indices, (B, N, K) neighbours ->
        (B, S, 3) points and (B, S, width) features."""
        rows = torch.arange(xyz.shape[0], device=xyz.device)[:, None, None]
        if features is None:  # the first level: a constant feature, the geometry comes from LocSE
            features = xyz.new_ones(xyz.shape[0], xyz.shape[1], 1)
        around = xyz[rows, neighbours]  # (B, N, K, 3)
        centre = xyz[:, :, None].expand_as(around)
        offset = centre - around
        encoding = self.encode(torch.cat([centre, around, offset, offset.norm(dim=-1, keepdim=True)], dim=-1))
        current = self.enter(features)
        for unit, pooling in enumerate(self.units):
            if unit:
                encoding = self.reproject[unit - 1](encoding)
            current = pooling(torch.cat([encoding, current[rows, neighbours]], dim=-1))
        out = self.activation(current + self.shortcut(features))  # (B, N, width)
        batch = rows[:, :, 0]
        pooled = out[batch[..., None], neighbours[batch, kept]].max(dim=2).values  # (B, S, width)
        return xyz[batch, kept], pooled
