"""`bspr`: a dual-branch descriptor after BSPR-Net (BEV branch + sparse point-voxel branch, attention fusion).

- BEV branch: a polar BEV image (rings x sectors; channels log density and highest point) through a CNN
  whose convolutions wrap around the azimuth (circular padding) and never stride along it. Its ring tokens
  pool the feature map by the magnitude of its FFT along the azimuth (shift-invariant pooling: a yaw of whole
  sectors leaves them unchanged, other yaws nearly so); its match map, a 1x1 projection of the feature map,
  rotates with the scan and is the place's payload: `rerank` compares two maps at every circular shift and
  returns the distance at the best one and that shift as the yaw.
- Sparse branch: `points` drawn from the prepared cloud by farthest-point sampling. Point features by LPFE
  (BSPR-Net): local PCA shape features of each point's ball (linearity, planarity, scattering, verticality)
  with its height, then KNN neighbourhoods with a positional encoding of (p_i, p_j, p_i - p_j, |p_i - p_j|)
  and attention-weighted aggregation. Voxel features from a small sparse U-Net (`lidarplace.models.sparse`)
  over the points' voxels, handed back to the points and added (SPVConv's point-voxel fusion); batch norm
  (so that the point features do not share one large component and NetVLAD tells scans apart), then NetVLAD.
- Fusion (BSPR-Net eqs. 18-21): the BEV ring tokens and the sparse NetVLAD cluster tokens go through
  self-attention, then each branch attends to the other (bidirectional cross-attention, residual), the two
  are flattened, concatenated and projected to `dim`; a linear skip from the BEV ring tokens is added (it keeps
  the BEV branch's accuracy), then batch norm (against a component shared by every scan) and L2 normalisation.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import Field
from torch import nn

from lidarplace.config import Config
from lidarplace.models.encoder import EncoderError, Reranked, wrap_angle
from lidarplace.models.layers import (
    AttentionBlock,
    NetVLAD,
    SparseUNet,
    aligned_similarity,
    gather_neighbours,
    knn,
    mlp,
    voxel_point_features,
)
from lidarplace.models.learned import LearnedEncoder, Preprocess
from lidarplace.scans.preprocess import farthest_point_sample
from lidarplace.scans.projections import in_view, polar_image


class BsprPreprocess(Preprocess):
    """bspr's preprocessing: the shared steps, the sparse branch's neighbourhoods and the polar BEV image."""

    max_range: float = Field(80.0, description="metres: farther points are left out")
    points: int = Field(1024, description="points the sparse branch samples (a view option: any checkpoint takes "
                                          "another number, docs/encoders.md)")
    neighbours: int = Field(12, description="KNN neighbours of each sampled point (LPFE)")
    rings: int = Field(32, description="rings of the polar BEV image")
    sectors: int = Field(96, description="azimuth sectors of the polar BEV image (across the field of view)")
    polar_range: float = Field(80.0, description="metres covered by the polar BEV image's rings")
    height_offset: float = Field(2.0, description="metres added to the heights of the BEV image (the mounting "
                                                  "height)")


class BsprNetwork(Config):
    """bspr's architecture options (the config's `network`)."""

    error: ClassVar[type[Exception]] = EncoderError
    unknown: ClassVar[str] = "unknown bspr option(s) {keys}; expected some of {fields}"

    dim: int = Field(256, description="length of the descriptor")
    bev_width: int = Field(64, description="channels of the BEV branch's CNN")
    bev_rings: int = Field(16, description="ring tokens of the BEV branch (the CNN's rings after its strides)")
    frequencies: int = Field(8, description="FFT magnitudes along the azimuth pooled per ring token")
    match_channels: int = Field(4, description="channels of the match map (the payload that re-ranking compares)")
    point_width: int = Field(64, description="width of the sparse branch's point features")
    clusters: int = Field(8, description="NetVLAD clusters of the sparse branch")
    ball_radius: float = Field(1.5, description="metres: ball of the local PCA shape features (LPFE)")
    conv_voxel: float = Field(1.0, description="metres: voxel of the sparse U-Net")
    voxel_width: int = Field(32, description="channels of the sparse U-Net")
    heads: int = Field(4, description="attention heads of the fusion")


BSPR_PREPROCESS = BsprPreprocess().model_dump(mode="json")
BSPR_DEFAULTS = BsprNetwork().model_dump(mode="json")


class CircularConv(nn.Module):
    """3x3 convolution over (ring, sector) images: circular padding along sectors (zeros where the sectors
    span a field of view short of 360 degrees, `periodic` False), zeros along rings; strides along rings only."""

    def __init__(self, in_channels: int, out_channels: int, ring_stride: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 3, stride=(ring_stride, 1))
        self.norm = nn.GroupNorm(4, out_channels)
        self.periodic = True

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.pad(x, (1, 1, 0, 0), mode="circular" if self.periodic else "constant")
        return F.relu(self.norm(self.conv(F.pad(x, (0, 0, 1, 1)))))


class BEVBranch(nn.Module):
    """Circular CNN over the polar image, pooled to `rings` rings. Two outputs:
    - ring tokens: per ring, the magnitude of the FFT along the azimuth for the lowest `frequencies`
      (a yaw rolls the feature map and leaves these unchanged), projected to `width`, with a learned
      embedding of the ring; unlike NetVLAD over pixels they keep how far from the sensor things are;
    - the match map: a 1x1 projection of the feature map to `match_channels`, which rotates with the scan;
      compared at the best circular shift it re-ranks candidates and gives their yaw, as ScanContext does
      with its raw matrix."""

    def __init__(self, width: int, rings: int, frequencies: int, match_channels: int):
        super().__init__()
        self.rings, self.frequencies = rings, frequencies
        self.cnn = nn.Sequential(CircularConv(2, 16), CircularConv(16, 32, 2), CircularConv(32, width),
                                 CircularConv(width, width))
        self.ring_tokens = nn.Linear(width * frequencies, width)
        self.ring_position = nn.Parameter(torch.zeros(1, rings, width))
        self.match = nn.Conv2d(width, match_channels, 1)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        features = self.cnn(image)
        features = F.adaptive_avg_pool2d(features, (self.rings, features.shape[3]))
        spectrum = torch.log1p(torch.fft.rfft(features, dim=3).abs()[..., :self.frequencies])  # (B, C, R, K)
        tokens = self.ring_tokens(spectrum.permute(0, 2, 1, 3).flatten(2)) + self.ring_position
        return F.normalize(tokens, dim=2), self.match(features)


def local_shape(points: torch.Tensor, index: torch.Tensor, distance: torch.Tensor, radius: float) -> torch.Tensor:
    """Per point: linearity, planarity, scattering, verticality of the covariance of its neighbours within
    `radius` (a ball query inside the KNN set), (B, N, 4)."""
    inside = (distance <= radius).float()[..., None]  # (B, N, k, 1); the point itself is always inside
    neighbours = gather_neighbours(points, index)
    mean = (neighbours * inside).sum(2, keepdim=True) / inside.sum(2, keepdim=True)
    centred = (neighbours - mean) * inside
    covariance = centred.transpose(2, 3) @ centred / inside.sum(2)[..., None]
    covariance = covariance + 1e-6 * torch.eye(3, device=points.device)
    values, vectors = torch.linalg.eigh(covariance)  # ascending
    small, middle, large = values[..., 0], values[..., 1], values[..., 2].clamp(min=1e-6)
    verticality = 1.0 - vectors[..., 2, 0].abs()  # normal = eigenvector of the smallest eigenvalue
    return torch.stack([(large - middle) / large, (middle - small) / large, small / large, verticality], -1)


class LPFE(nn.Module):
    """Local point feature extraction: shape features, KNN positional encoding, attentive aggregation."""

    def __init__(self, width: int, radius: float):
        super().__init__()
        self.radius = radius
        self.embed = mlp(5, width // 2)
        self.position = mlp(10, width // 2)
        self.score = nn.Linear(width, width)
        self.out = mlp(width, width)

    def forward(self, points: torch.Tensor, index: torch.Tensor, distance: torch.Tensor) -> torch.Tensor:
        shape = local_shape(points, index, distance, self.radius)
        features = gather_neighbours(self.embed(torch.cat([points[..., 2:3] / 10.0, shape], -1)), index)
        centre = points[:, :, None].expand(-1, -1, index.shape[2], -1)
        neighbour = gather_neighbours(points, index)
        encoding = self.position(torch.cat([centre, neighbour, centre - neighbour, distance[..., None]], -1) / 10.0)
        local = torch.cat([features, encoding], -1)  # (B, N, k, C)
        weights = torch.softmax(self.score(local), dim=2)
        return self.out((weights * local).sum(2))


class SparseBranch(nn.Module):
    def __init__(self, width: int, clusters: int, radius: float, conv_voxel: float, voxel_width: int):
        super().__init__()
        self.conv_voxel = conv_voxel
        self.lpfe = LPFE(width, radius)
        self.voxel_embed = mlp(3, voxel_width)
        self.unet = SparseUNet(voxel_width, voxel_width, width)
        self.point_norm = nn.BatchNorm1d(width)
        self.vlad = NetVLAD(width, clusters)

    def forward(self, points: torch.Tensor, index: torch.Tensor, distance: torch.Tensor) -> torch.Tensor:
        features = (self.lpfe(points, index, distance)
                    + voxel_point_features(points / self.conv_voxel, self.voxel_embed, self.unet))
        return self.vlad(self.point_norm(features.transpose(1, 2)).transpose(1, 2))


class BSPRNet(nn.Module):
    def __init__(self, dim: int, bev_width: int, bev_rings: int, frequencies: int, match_channels: int,
                 point_width: int, clusters: int, ball_radius: float, conv_voxel: float, voxel_width: int,
                 heads: int):
        super().__init__()
        self.bev = BEVBranch(bev_width, bev_rings, frequencies, match_channels)
        self.sparse = SparseBranch(point_width, clusters, ball_radius, conv_voxel, voxel_width)
        width = max(bev_width, point_width)
        self.bev_tokens = nn.Linear(bev_width, width)
        self.sparse_tokens = nn.Linear(point_width, width)
        self.bev_self, self.sparse_self = AttentionBlock(width, heads), AttentionBlock(width, heads)
        self.bev_cross, self.sparse_cross = AttentionBlock(width, heads), AttentionBlock(width, heads)
        self.project = nn.Linear((bev_rings + clusters) * width, dim)
        self.bev_skip = nn.Linear(bev_rings * width, dim)
        self.descriptor_norm = nn.BatchNorm1d(dim)

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, Any]:
        bev, match = self.bev(batch["polar"])
        sparse = self.sparse(batch["points"], batch["neighbours"], batch["distances"])
        bev_self = self.bev_self(self.bev_tokens(bev))
        sparse_self = self.sparse_self(self.sparse_tokens(sparse))
        bev_fused = self.bev_cross(bev_self, sparse_self)
        sparse_fused = self.sparse_cross(sparse_self, bev_self)
        descriptor = (self.project(torch.cat([bev_fused.flatten(1), sparse_fused.flatten(1)], 1))
                      + self.bev_skip(bev.flatten(1)))
        return {"descriptor": F.normalize(self.descriptor_norm(descriptor), dim=1), "match": match,
                "branches": [F.normalize(bev.flatten(1), dim=1), NetVLAD.flatten(sparse)]}


class BSPR(LearnedEncoder):
    name = "bspr"
    version = "3"
    network_config = BsprNetwork
    preprocess_config = BsprPreprocess

    view_options = ("fov_deg", "points")

    def with_view(self, preprocess: dict[str, Any], view: dict[str, Any]) -> dict[str, Any]:
        """`fov_deg`: degrees of azimuth the sensor sees ahead (+x), e.g. 70.4 for a Livox Avia (its sensor
        profile's horizontal field of view); left out of the config at 360. `points`: how many points the sparse
        branch samples (the checkpoint's own by default, 1024 for the bundled weights); its NetVLAD takes any
        number, and 512 costs 0.1 points of recall@1 for a third less time (docs/encoders.md)."""
        fov = view.get("fov_deg", preprocess.get("fov_deg", 360.0))
        if isinstance(fov, bool) or not isinstance(fov, int | float) or not 0 < fov <= 360:
            raise EncoderError(f"fov_deg must be a number of degrees of azimuth in (0, 360], got {fov!r}")
        points = view.get("points", preprocess["points"])
        if isinstance(points, bool) or not isinstance(points, int) or points < preprocess["neighbours"]:
            raise EncoderError(f"points must be a whole number of sampled points, at least the "
                               f"{preprocess['neighbours']} neighbours of each, got {points!r}")
        kept = {key: value for key, value in preprocess.items() if key != "fov_deg"} | {"points": points}
        return kept if fov == 360 else {**kept, "fov_deg": float(fov)}

    @property
    def fov_deg(self) -> float:
        return self.preprocess.get("fov_deg", 360.0)

    def build_network(self, network: dict[str, Any]) -> nn.Module:
        built = BSPRNet(**network)
        for layer in built.bev.cnn:
            layer.periodic = self.fov_deg == 360
        return built

    def polar(self, cloud: np.ndarray) -> np.ndarray:
        """(2, rings, sectors) float32: log(1 + voxel count) and highest z + height_offset (0 where empty); the
        sectors span the field of view."""
        options = self.preprocess
        shape = {"rings": options["rings"], "sectors": options["sectors"], "max_range": options["polar_range"],
                 "fov_deg": self.fov_deg}
        density = polar_image(cloud, reduction="density", check_input=False, **shape)
        height = polar_image(cloud, reduction="max-height", height_offset=options["height_offset"],
                             check_input=False, **shape)
        return np.stack([np.log1p(density), np.clip(height, 0.0, None) / 10.0]).astype(np.float32)

    def in_view(self, cloud: np.ndarray) -> np.ndarray:
        """The points of a prepared cloud within the field of view (all of them at 360 degrees)."""
        if self.fov_deg == 360:
            return cloud
        inside = in_view(cloud, self.fov_deg)
        if inside.sum() < self.preprocess["neighbours"]:
            raise EncoderError(f"the scan has {int(inside.sum())} prepared points within its {self.fov_deg} degree "
                               f"field of view ahead (+x); expected at least {self.preprocess['neighbours']}")
        return cloud[inside]

    def network_inputs(self, cloud: np.ndarray, seed: int) -> dict[str, np.ndarray]:
        cloud = self.in_view(cloud)
        points = farthest_point_sample(cloud, self.preprocess["points"], seed, check_input=False)
        neighbours, distances = knn(points, self.preprocess["neighbours"])
        return {"polar": self.polar(cloud), "points": points, "neighbours": neighbours, "distances": distances}

    @property
    def reranks(self) -> bool:
        return True

    def payloads(self, output: dict[str, Any]) -> list[np.ndarray]:
        return list(output["match"].to(torch.float16).cpu().numpy())

    def rerank(self, query_payload: np.ndarray, candidate_payloads: np.ndarray) -> Reranked:
        """Distance 1 - cosine of the match maps at the best circular shift; the shift is the yaw. Across a field
        of view short of 360 degrees the shifts go up to half of it, not around, and what a shift moves out of
        view counts as unmatched."""
        query, candidates = np.asarray(query_payload), np.asarray(candidate_payloads)
        shape = (self.config["network"]["match_channels"], self.config["network"]["bev_rings"],
                 self.preprocess["sectors"])
        if query.shape != shape or candidates.ndim != 4 or candidates.shape[1:] != shape:
            raise EncoderError(f"expected a query match map of shape {shape} and a stack of them for the "
                               f"candidates, got shapes {query.shape} and {candidates.shape}")
        with torch.inference_mode():
            similarity, shift = aligned_similarity(torch.from_numpy(query.astype(np.float32)),
                                                   torch.from_numpy(candidates.astype(np.float32)),
                                                   periodic=self.fov_deg == 360)
        yaw = shift.numpy() * np.radians(self.fov_deg) / shape[2]
        return Reranked(distances=1.0 - similarity.double().numpy(), yaws=wrap_angle(yaw))

    def bev_descriptor(self, points: np.ndarray) -> np.ndarray:
        """The BEV branch's own L2-normalised ring-token vector of one scan (for checking its yaw invariance)."""
        image = torch.from_numpy(self.polar(self.prepare(points)))[None].to(self.device)
        with torch.inference_mode():
            return F.normalize(self.network.bev(image)[0].flatten(1), dim=1)[0].cpu().numpy()
