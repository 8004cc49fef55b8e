"""Sparse voxel convolution in plain torch, correct on CPU with any number of threads.

spconv 2.3.8 cannot train on CPU (its backward needs CUDA) and its CPU gather/scatter is wrong with more
than one torch thread (DESIGN.md), so the sparse branches use this instead. A convolution is a sum over
kernel offsets: the input site of every (output site, offset) pair is found at once by binary search over
sorted integer keys of the voxel coordinates (one search a layer instead of one an offset); then, offset by
offset, the input features of the pairs found are multiplied by that offset's weight matrix and added into the
outputs with `index_add`. Everything is differentiable by autograd.

Coordinates are int64 (N, 4) rows of (batch, x, y, z) in voxel units of the tensor's own stride. The
convolution matches dense `conv3d` with padding (k - 1) // 2 for odd kernels (0 for even ones), evaluated at
the active output sites: the input sites for submanifold convolutions (stride 1), the sites coords // stride
for strided ones; `SparseConvTranspose3d` matches dense `conv_transpose3d` with kernel = stride at given sites.
A tensor with a `period` wraps around along x (an azimuth axis, coordinates in [0, period)): there the
convolution matches dense `conv3d` with circular padding along x.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class SparseTensor:
    coords: torch.Tensor  # (N, 4) int64: batch, x, y, z
    feats: torch.Tensor  # (N, C)
    stride: int = 1  # voxel size of these coordinates, in units of the finest voxel
    period: int | None = None  # x wraps around after this many finest voxels (a multiple of every stride)

    def __post_init__(self):
        if self.coords.ndim != 2 or self.coords.shape[1] != 4:
            raise ValueError(f"coords must be (N, 4) rows of batch, x, y, z; got shape {tuple(self.coords.shape)}")
        if self.feats.ndim != 2 or len(self.feats) != len(self.coords):
            raise ValueError(f"feats must be (N, C) with N = {len(self.coords)}; got {tuple(self.feats.shape)}")

    def replace(self, feats: torch.Tensor) -> SparseTensor:
        return SparseTensor(self.coords, feats, self.stride, self.period)

    @property
    def batch_size(self) -> int:
        return int(self.coords[:, 0].max()) + 1 if len(self.coords) else 0


def unique_rows(coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """`torch.unique(coords, dim=0, return_inverse=True)` for int64 (N, D) rows, through one integer key a row:
    the same sorted rows and inverse, without the row-wise sort that makes `dim=0` slow on the CPU."""
    if len(coords) == 0:
        return coords, torch.zeros(0, dtype=torch.long, device=coords.device)
    low = coords.min(0).values
    extent = coords.max(0).values + 1 - low
    keys, inverse = torch.unique(_keys(coords, low, extent), return_inverse=True)
    rows = []
    for size in reversed(extent.tolist()):
        rows.append(keys % size)
        keys = torch.div(keys, size, rounding_mode="floor")
    return torch.stack(rows[::-1], 1) + low, inverse


def voxelize(points: list[torch.Tensor], voxel_size: float, features: list[torch.Tensor] | None = None) -> SparseTensor:
    """Quantise a batch of clouds to voxels; each voxel's feature is the mean of its points' features
    (their coordinates relative to the voxel centre when no features are given)."""
    coords, feats = [], []
    for b, cloud in enumerate(points):
        grid = torch.floor(cloud[:, :3] / voxel_size).long()
        feature = features[b] if features is not None else cloud[:, :3] / voxel_size - grid - 0.5
        unique, inverse = unique_rows(grid)
        total = torch.zeros(len(unique), feature.shape[1], dtype=feature.dtype).index_add_(0, inverse, feature)
        count = torch.zeros(len(unique), dtype=feature.dtype).index_add_(0, inverse, torch.ones_like(inverse,
                                                                                                     dtype=feature.dtype))
        coords.append(torch.cat([torch.full((len(unique), 1), b, dtype=torch.long), unique], dim=1))
        feats.append(total / count[:, None])
    return SparseTensor(torch.cat(coords), torch.cat(feats))


def _keys(coords: torch.Tensor, low: torch.Tensor, extent: torch.Tensor) -> torch.Tensor:
    """One int64 key per row of (..., D) coordinates inside the box [low, low + extent), ordered as the rows."""
    shifted = coords - low
    keys = shifted[..., 0]
    for axis in range(1, coords.shape[-1]):
        keys = keys * extent[axis] + shifted[..., axis]
    return keys


def _table(coords: torch.Tensor, low: torch.Tensor, extent: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
    """For every query key, the row of `coords` with that key, or len(coords) where there is none."""
    sorted_keys, order = torch.sort(_keys(coords, low, extent))
    position = torch.searchsorted(sorted_keys, queries).clamp(max=len(sorted_keys) - 1)
    return torch.where(sorted_keys[position] == queries, order[position], len(coords))


def _apply(feats: torch.Tensor, out_rows: torch.Tensor, in_rows: torch.Tensor, offsets: torch.Tensor,
           weight: torch.Tensor, out_count: int) -> torch.Tensor:
    """Sum, over the (output row, input row, offset) triples, of the input's features times that offset's weights:
    one matrix product and `index_add` an offset, over its triples only (most of a site's neighbours are empty)."""
    order = torch.argsort(offsets, stable=True)
    counts = torch.bincount(offsets, minlength=len(weight)).tolist()
    out = feats.new_zeros(out_count, weight.shape[2])
    for k, (outs, ins) in enumerate(zip(out_rows[order].split(counts), in_rows[order].split(counts), strict=True)):
        if len(outs):
            out = out.index_add(0, outs, feats.index_select(0, ins) @ weight[k])
    return out


def kernel_offsets(kernel_size: int, dilation: int = 1) -> torch.Tensor:
    pad = (kernel_size - 1) // 2 if kernel_size % 2 else 0
    steps = [d - pad for d in range(kernel_size)]
    return torch.tensor(list(itertools.product(steps, repeat=3)), dtype=torch.long) * dilation


class SparseConv3d(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1,
                 dilation: int = 1, bias: bool = True):
        super().__init__()
        if stride > 1 and dilation > 1:
            raise ValueError("a strided sparse convolution cannot also be dilated")
        self.kernel_size, self.stride, self.dilation = kernel_size, stride, dilation
        self.register_buffer("offsets", kernel_offsets(kernel_size, dilation), persistent=False)
        self.weight = nn.Parameter(torch.empty(kernel_size ** 3, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        nn.init.kaiming_uniform_(self.weight.view(-1, out_channels).T, a=math.sqrt(5))

    def forward(self, x: SparseTensor) -> SparseTensor:
        if x.period is not None and x.period % (x.stride * self.stride):
            raise ValueError(f"a period of {x.period} voxels cannot be strided to {x.stride * self.stride}")
        spatial = x.coords[:, 1:]
        if self.stride == 1:
            out_coords = x.coords
        else:
            out_coords = unique_rows(torch.cat([x.coords[:, :1], torch.div(spatial, self.stride,
                                                                           rounding_mode="floor")], 1))[0]
        # input site of output o under offset d: o * stride + d, for every (output, offset) pair at once
        reach = self.offsets.abs().max() + self.stride
        low = torch.cat([x.coords.min(0).values[:1], spatial.min(0).values - reach])
        extent = torch.cat([x.coords.max(0).values[:1] + 1, spatial.max(0).values + reach + 1]) - low
        target = out_coords[:, None, :].repeat(1, len(self.offsets), 1)
        target[..., 1:] = target[..., 1:] * self.stride + self.offsets
        if x.period is not None:
            target[..., 1] %= x.period // x.stride
        table = _table(x.coords, low, extent, _keys(target, low, extent))
        out_rows, offsets = torch.nonzero(table < len(x.coords), as_tuple=True)
        feats = _apply(x.feats, out_rows, table[out_rows, offsets], offsets, self.weight, len(out_coords))
        if self.bias is not None:
            feats = feats + self.bias
        return SparseTensor(out_coords, feats, x.stride * self.stride, x.period)


class SparseConvTranspose3d(nn.Module):
    """Upsampling by `stride` onto given finer sites (those of the skip connection in a U-Net)."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 2, bias: bool = True):
        super().__init__()
        self.stride = stride
        self.register_buffer("offsets", kernel_offsets(stride), persistent=False)
        self.weight = nn.Parameter(torch.empty(stride ** 3, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        nn.init.kaiming_uniform_(self.weight.view(-1, out_channels).T, a=math.sqrt(5))

    def forward(self, x: SparseTensor, target_coords: torch.Tensor) -> SparseTensor:
        # fine site f takes coarse site f // stride through offset f - stride * (f // stride)
        parent = target_coords.clone()
        parent[:, 1:] = torch.div(target_coords[:, 1:], self.stride, rounding_mode="floor")
        low = x.coords.min(0).values.clone()
        extent = x.coords.max(0).values + 1 - low
        inside = ((parent >= low) & (parent < low + extent)).all(1)
        keys = torch.full((len(parent),), -1, dtype=torch.long, device=parent.device)
        keys[inside] = _keys(parent[inside], low, extent)
        rows = _table(x.coords, low, extent, keys)
        remainder = target_coords[:, 1:] - parent[:, 1:] * self.stride
        offset = (remainder[:, 0] * self.stride + remainder[:, 1]) * self.stride + remainder[:, 2]
        found = torch.nonzero(rows < len(x.coords)).squeeze(1)
        feats = _apply(x.feats, found, rows[found], offset[found], self.weight, len(target_coords))
        if self.bias is not None:
            feats = feats + self.bias
        return SparseTensor(target_coords, feats, x.stride // self.stride, x.period)


def to_dense(x: SparseTensor, shape: tuple[int, int, int]) -> torch.Tensor:
    """(B, C, X, Y, Z) dense grid of a sparse tensor whose coordinates are non-negative and inside `shape`."""
    dense = x.feats.new_zeros(x.batch_size, x.feats.shape[1], *shape)
    b, i, j, k = x.coords.T
    dense[b, :, i, j, k] = x.feats
    return dense
