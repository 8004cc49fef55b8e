"""Building blocks of the learned encoders: pooling (GeM, NetVLAD), attention blocks, point-voxel glue.

Point sets travel as dense (B, N, C) tensors: every scan is resampled to the same point budget, so batching
needs no padding or masks.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree
from torch import nn

from lidarplace.models.sparse import SparseConv3d, SparseConvTranspose3d, SparseTensor, unique_rows


def mlp(*widths: int) -> nn.Sequential:
    """Shared per-point MLP: Linear + LayerNorm + ReLU between each pair of widths."""
    layers: list[nn.Module] = []
    for low, high in zip(widths[:-1], widths[1:], strict=True):
        layers += [nn.Linear(low, high), nn.LayerNorm(high), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class GeM(nn.Module):
    """Generalised mean pooling over axis 1 of (B, N, C) with a learned exponent p (p = 1 mean, p -> inf max)."""

    def __init__(self, p: float = 3.0, eps: float = 1e-6):
        super().__init__()
        self.p = nn.Parameter(torch.tensor(float(p)))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.clamp(min=self.eps).pow(self.p).mean(dim=1).pow(1.0 / self.p)


def aligned_similarity(query: torch.Tensor, candidates: torch.Tensor,
                       periodic: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Cosine similarity of (..., C, R, S) maps at the best shift along S, and that shift (candidate column
    k + shift matches query column k): the correlation for every shift at once through the FFT. Circular
    shifts when `periodic`; otherwise shifts of up to S // 2 either way over zeros, so that what a shift moves
    out of the map counts as unmatched. `query` broadcasts against `candidates`."""
    sectors = query.shape[-1]
    length = sectors if periodic else 2 * sectors
    spectrum = torch.fft.rfft(candidates, n=length, dim=-1) * torch.conj(torch.fft.rfft(query, n=length, dim=-1))
    correlation = torch.fft.irfft(spectrum.sum((-3, -2)), n=length, dim=-1)  # (..., length)
    shifts = torch.arange(length, device=correlation.device)
    if not periodic:
        reach = sectors // 2
        shifts = torch.cat([shifts[:reach + 1], shifts[:reach] - reach])
        correlation = torch.cat([correlation[..., :reach + 1], correlation[..., length - reach:]], dim=-1)
    norms = query.flatten(-3).norm(dim=-1) * candidates.flatten(-3).norm(dim=-1)
    best, index = correlation.max(-1)
    return best / norms.clamp(min=1e-12), shifts[index]


class NetVLAD(nn.Module):
    """NetVLAD (Arandjelovic et al. 2016): soft-assigned residuals of N local features to K learned centres.

    Returns the intra-normalised residuals as K tokens (B, K, C); `flatten` turns them into the classic
    L2-normalised K * C vector. The tokens are a sum over the N inputs, so they do not depend on their order.
    """

    def __init__(self, dim: int, clusters: int):
        super().__init__()
        self.assign = nn.Linear(dim, clusters)
        self.centres = nn.Parameter(torch.randn(clusters, dim) * 0.1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        soft = torch.softmax(self.assign(x), dim=2)  # (B, N, K)
        residual_sum = torch.einsum("bnk,bnc->bkc", soft, x) - soft.sum(1)[..., None] * self.centres
        return F.normalize(residual_sum, dim=2)

    @staticmethod
    def flatten(tokens: torch.Tensor) -> torch.Tensor:
        return F.normalize(tokens.flatten(1), dim=1)


class AttentionBlock(nn.Module):
    """Pre-norm multi-head attention of `query` tokens over `context` tokens (self-attention when they are
    the same tensor), with a residual, then a residual feed-forward: the standard transformer layer."""

    def __init__(self, dim: int, heads: int = 4, expansion: int = 2):
        super().__init__()
        self.norm_query = nn.LayerNorm(dim)
        self.norm_context = nn.LayerNorm(dim)
        self.attention = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm_ff = nn.LayerNorm(dim)
        self.feed_forward = nn.Sequential(nn.Linear(dim, expansion * dim), nn.GELU(), nn.Linear(expansion * dim, dim))

    def forward(self, query: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        q = self.norm_query(query)
        kv = q if context is None else self.norm_context(context)
        x = query + self.attention(q, kv, kv, need_weights=False)[0]
        return x + self.feed_forward(self.norm_ff(x))


def knn(points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (N, k) int64 of each point's k nearest neighbours (itself first) and their float32 distances,
    from a KD-tree (much cheaper on CPU than all pairwise distances)."""
    distance, index = cKDTree(points).query(points, k=min(k, len(points)))
    return index.astype(np.int64), distance.astype(np.float32)


def gather_neighbours(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """values (B, N, C), index (B, N, k) -> (B, N, k, C). (`index_select` on the flattened batch: advanced
    indexing with a batch index took 6 times as long on CPU.)"""
    batch, count = values.shape[:2]
    offset = torch.arange(batch, device=values.device)[:, None, None] * count
    rows = values.reshape(batch * count, -1).index_select(0, (index + offset).reshape(-1))
    return rows.view(*index.shape, values.shape[2])


class PointVoxelMap:
    """Which voxel each point of a batch of equal-sized clouds (B, N, 3), in voxel units, falls in.

    `to_voxels` averages point features per voxel into a SparseTensor; `to_points` hands each point the
    feature of its voxel (SPVConv's voxelise and devoxelise with nearest interpolation). With a `period`
    the first coordinate wraps around (cylindrical coordinates in [0, period) along the azimuth).
    """

    def __init__(self, grid: torch.Tensor, period: int | None = None):
        batch, count = grid.shape[:2]
        device = grid.device
        voxels = torch.floor(grid).long().reshape(-1, 3)
        if period is not None:
            voxels[:, 0] %= period
        batch_index = torch.arange(batch, device=device).repeat_interleave(count)[:, None]
        self.coords, self.inverse = unique_rows(torch.cat([batch_index, voxels], 1))
        self.counts = torch.zeros(len(self.coords), device=device).index_add_(
            0, self.inverse, torch.ones(len(self.inverse), device=device))
        self.shape = (batch, count)
        self.period = period

    def to_voxels(self, feats: torch.Tensor) -> SparseTensor:
        flat = feats.reshape(-1, feats.shape[-1])
        total = flat.new_zeros(len(self.coords), flat.shape[1]).index_add(0, self.inverse, flat)
        return SparseTensor(self.coords, total / self.counts[:, None], period=self.period)

    def to_points(self, voxels: SparseTensor) -> torch.Tensor:
        return voxels.feats.index_select(0, self.inverse).reshape(*self.shape, -1)


def voxel_point_features(grid: torch.Tensor, embed: nn.Module, unet: nn.Module,
                         period: int | None = None) -> torch.Tensor:
    """Each point's feature from a sparse U-Net over the voxels of `grid` ((B, N, 3) points in voxel units):
    the points' offsets inside their voxels, embedded and averaged per voxel, through `unet`, and handed back
    to the points (SPVConv's point-voxel fusion)."""
    mapping = PointVoxelMap(grid, period)
    offsets = grid - torch.floor(grid) - 0.5
    return mapping.to_points(unet(mapping.to_voxels(embed(offsets))))


class SparseBlock(nn.Module):
    """Sparse convolution, LayerNorm over channels, ReLU."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1):
        super().__init__()
        self.conv = SparseConv3d(in_channels, out_channels, kernel_size, stride)
        self.norm = nn.LayerNorm(out_channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        x = self.conv(x)
        return x.replace(F.relu(self.norm(x.feats)))


class SparseUNet(nn.Module):
    """Two-level sparse U-Net: a submanifold block, a strided block down, a block at half resolution, and a
    transposed convolution back onto the input sites added to the skip connection; then a linear map to
    `out_channels`."""

    def __init__(self, in_channels: int, width: int, out_channels: int):
        super().__init__()
        self.stem = SparseBlock(in_channels, width)
        self.down = SparseBlock(width, 2 * width, kernel_size=2, stride=2)
        self.middle = SparseBlock(2 * width, 2 * width)
        self.up = SparseConvTranspose3d(2 * width, width, stride=2)
        self.out = nn.Linear(width, out_channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        skip = self.stem(x)
        coarse = self.middle(self.down(skip))
        up = self.up(coarse, skip.coords)
        return skip.replace(self.out(F.relu(skip.feats + up.feats)))
