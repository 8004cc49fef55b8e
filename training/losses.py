"""Metric losses on a batch of L2-normalised descriptors, with positives and negatives known per pair.

`positive[i, j]` and `negative[i, j]` are boolean (B, B) masks (never true on the diagonal); pairs that are
neither (between the positive and negative radii) do not count.

- `batch_hard_triplet`: for each anchor with a positive and a negative in the batch, its farthest positive
  and nearest negative (Euclidean distance of the descriptors), hinge with `margin` (Hermans et al. 2017).
- `aligned_triplet`: the same on match maps compared at their best shift, circular unless the maps span a
  field of view short of 360 degrees (`lidarplace.models.layers.aligned_similarity`), the distance of unit
  vectors sqrt(2 - 2 cos).
- `multi_similarity`: Wang et al. 2019 with their pair mining (epsilon) and weighting (alpha, beta, lambda).
- `ordered_triplets`: every triplet (a, p, n) of one world with p within `radius` metres of a and n at least
  `gap` metres farther from a than p, hinge with `margin` on their descriptor distances (mean over those
  triplets), so that nearer places rank above farther ones through the whole range a pnv query can be from
  its database, not only at the positive and negative radii.
"""

from __future__ import annotations

import torch

from lidarplace.models.layers import aligned_similarity


def batch_hard_triplet(descriptors: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor,
                       margin: float = 0.2) -> torch.Tensor:
    return hard_triplet_of_distances(torch.cdist(descriptors, descriptors), positive, negative, margin)


def aligned_distances(maps: torch.Tensor, periodic: bool = True) -> torch.Tensor:
    """(B, B) distances sqrt(2 - 2 cos) of unit match maps at their best shift (circular when `periodic`)."""
    similarity, _ = aligned_similarity(maps[:, None], maps[None, :], periodic)
    return (2.0 - 2.0 * similarity).clamp(min=1e-8).sqrt()


def aligned_triplet(maps: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor,
                    margin: float = 0.2, periodic: bool = True) -> torch.Tensor:
    return hard_triplet_of_distances(aligned_distances(maps, periodic), positive, negative, margin)


def hard_triplet_of_distances(distance: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor,
                              margin: float) -> torch.Tensor:
    usable = positive.any(1) & negative.any(1)
    if not usable.any():
        return distance.sum() * 0.0
    hardest_positive = torch.where(positive, distance, torch.full_like(distance, -1.0)).max(1).values
    hardest_negative = torch.where(negative, distance, torch.full_like(distance, 1e3)).min(1).values
    return torch.relu(hardest_positive - hardest_negative + margin)[usable].mean()


def multi_similarity(descriptors: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor,
                     alpha: float = 2.0, beta: float = 50.0, base: float = 0.5, epsilon: float = 0.1) -> torch.Tensor:
    similarity = descriptors @ descriptors.T
    big = torch.full_like(similarity, 1e3)
    hardest_negative = torch.where(negative, similarity, -big).max(1, keepdim=True).values
    hardest_positive = torch.where(positive, similarity, big).min(1, keepdim=True).values
    mined_positive = positive & (similarity - epsilon < hardest_negative)
    mined_negative = negative & (similarity + epsilon > hardest_positive)
    usable = positive.any(1) & negative.any(1)
    if not usable.any():
        return descriptors.sum() * 0.0
    positive_term = torch.log1p((torch.exp(-alpha * (similarity - base)) * mined_positive).sum(1)) / alpha
    negative_term = torch.log1p((torch.exp(beta * (similarity - base)) * mined_negative).sum(1)) / beta
    return (positive_term + negative_term)[usable].mean()


def ordered_triplets(distance: torch.Tensor, metres: torch.Tensor, same_world: torch.Tensor, radius: float,
                     gap: float, margin: float) -> torch.Tensor:
    """`distance`: (B, B) descriptor distances; `metres`: (B, B) distances of the frames' positions."""
    near = same_world & (metres < radius) & ~torch.eye(len(metres), dtype=torch.bool, device=metres.device)
    farther = same_world[:, None, :] & (metres[:, None, :] > metres[:, :, None] + gap)
    triplets = near[:, :, None] & farther
    if not triplets.any():
        return distance.sum() * 0.0
    return torch.relu(distance[:, :, None] - distance[:, None, :] + margin)[triplets].mean()


LOSSES = {"triplet": batch_hard_triplet, "multi-similarity": multi_similarity}
