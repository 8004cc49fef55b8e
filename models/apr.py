"""APR: absolute pose regression from one LiDAR scan, after APR-BiCA ("APR-BiCA: LiDAR-based absolute pose
regression with bidirectional cross attention and gating unit", section III: point and range-image branches fused
by bidirectional cross-attention and a gating unit).

- point branch: PointNet++ set abstraction (farthest-point sampling, ball query, shared MLP, max-pool per
  group; a last level without a radius applies its MLP to each point of the level before, as Table 2's SA3),
  or RandLALoc's backbone (`point_backbone="randla"`, `lidarplace.models.randla`), and attention feature
  learning, F_L = Transformer(sigmoid(W2 ReLU(W1 F)) F) (eq. 1);
- range-image branch: a ResNet on the spherical range image (`lidarplace.scans.projections`), its last
  feature map flattened into tokens, and a linear layer aligning them to the point feature size;
- fusion: bidirectional cross-attention, point tokens attending to range tokens and range tokens to point
  tokens, each with a residual (eqs. 4-7); a gating unit rho = sigmoid(W [F_L'; F_P'] + b),
  F_f = rho F_L' + (1 - rho) F_P' (eqs. 8-9); then F_F = LN(F_f) + FFN(LN(F_f)) (eq. 10);
- three heads (point, range, fused), each a position and an orientation branch of fully connected layers
  with dropout, giving translation (3) and log-quaternion (3);
- loss per head |t - t'|_1 e^-alpha + alpha + |log q - log q'|_1 e^-beta + beta with learnable alpha, beta
  (eq. 11), summed over the heads (eq. 12).

The PointNet++ sees coordinates divided by `point_scale`; its radii are in those units. `PRESETS` holds the
paper's sizes (`paper`: Table 2 and section 4.2, radii 0.2 and 0.4 on clouds divided by the 80 m crop range;
docs/pose.md says why) and the CPU-sized default (`cpu`).

The grouping (which points are centres, which are their neighbours) depends only on distances, so a rigid
motion of the cloud leaves it unchanged: `sample_groups` computes it once, outside the network, and training
reuses it for every augmented copy of a cached frame.

Translations are regressed normalised by the map's mean and scale (`PoseNormalisation`, stored in the
checkpoint); rotations as the log of the unit quaternion (w >= 0) of world_R_sensor.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load as load_tensors
from scipy.spatial import cKDTree
from torch import nn

from lidarplace.models.apr_config import AprConfig
from lidarplace.models.pose_common import (
    ConfidenceModel,
    PoseModelError,
    PoseNormalisation,
    place_descriptors,
    place_encoder,
    rigid_fit,
)
from lidarplace.models.randla import RandLALevel, randla_groups
from lidarplace.scans.poses import pose_errors
from lidarplace.scans.preprocess import crop_range, farthest_point_indices, random_sample, voxel_downsample
from lidarplace.scans.projections import range_image
from lidarplace.scans.sensor_inference import scan_mismatch
from lidarplace.scans.sensors import get_sensor

WEIGHTS, META = "model.safetensors", "apr.json"  # a checkpoint folder (`lidarplace.training.apr` writes it)
FORMAT = "lidarplace-apr/2"


def sample_points(points: np.ndarray, config: AprConfig, seed: int = 0) -> np.ndarray:
    """The cloud the point branch sees: (points, 3) metres, farthest-point sampled after voxelising."""
    cloud = points[:, :3] if config.sample_voxel == 0 else voxel_downsample(points[:, :3], config.sample_voxel)
    if config.point_backbone == "randla":  # RandLALoc samples at random
        return random_sample(cloud, config.points, seed).astype(np.float32)
    chosen = farthest_point_indices(cloud, config.points, seed)
    return cloud[np.resize(chosen, config.points)].astype(np.float32)


def range_cloud(points: np.ndarray, config: AprConfig, seed: int = 0) -> np.ndarray:
    """The points a range image is projected from: `range_points` of them drawn at random (0: all)."""
    return points if config.range_points == 0 else random_sample(points, config.range_points, seed)


def project_range(points: np.ndarray, config: AprConfig) -> np.ndarray:
    """(2, H, W) range image, range divided by max_range, intensity."""
    image = range_image(points, config.sensor, config.range_height, config.range_width)
    image[0] /= config.max_range
    return image


def cropped_cloud(points: np.ndarray, config: AprConfig) -> np.ndarray:
    """The cloud within max_range; refused when it has fewer than 2 points there."""
    points = np.asarray(points, np.float32)
    if points.ndim != 2 or points.shape[1] not in (3, 4) or not len(points):
        raise PoseModelError(f"expected an (N, 3) or (N, 4) cloud with points, got shape {points.shape}")
    cloud = crop_range(points, 0.0, config.max_range)
    if len(cloud) < 2:
        raise PoseModelError(f"the scan has {len(cloud)} points within {config.max_range:g} m; the pose model "
                             "needs a scan with points around the sensor")
    return cloud


def cropped_inputs(cloud: np.ndarray, config: AprConfig, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The model's inputs from a cloud cropped already (`cropped_cloud`): (points, 3) metres and the (2, H, W)
    range image."""
    return sample_points(cloud, config, seed), project_range(range_cloud(cloud, config, seed), config)


def prepare_inputs(points: np.ndarray, config: AprConfig, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The model's inputs from one cloud: (points, 3) metres and the (2, H, W) range image."""
    return cropped_inputs(cropped_cloud(points, config), config, seed)


Groups = list[tuple[np.ndarray, np.ndarray | None]]


def sample_groups(xyz: np.ndarray, config: AprConfig, seed: int = 0) -> Groups:
    """Per set-abstraction level, the indices of its centres among the points of the level before (S,) and of
    each centre's neighbours among them (S, K): the K nearest within the radius, the nearest repeated where fewer
    lie within it; None for a level without a radius. Invariant to rigid motions of `xyz` (metres). For the
    RandLA backbone, `lidarplace.models.randla.randla_groups`."""
    if config.point_backbone == "randla":
        return randla_groups(xyz, config.randla_levels, seed)
    groups, points = [], np.asarray(xyz, np.float64) / config.point_scale
    for centres, radius, neighbours, _ in config.set_abstraction:
        if radius is None:
            groups.append((np.arange(len(points)), None))
            continue
        chosen = np.resize(farthest_point_indices(points, centres, seed), centres)
        distance, index = cKDTree(points).query(points[chosen], k=min(neighbours, len(points)),
                                                distance_upper_bound=radius)
        index = index.reshape(centres, -1)
        index = np.where(np.isfinite(distance.reshape(centres, -1)), index, index[:, :1])
        missing = neighbours - index.shape[1]  # a cloud of fewer points than neighbours: repeat the nearest
        groups.append((chosen, np.hstack([index, np.repeat(index[:, :1], missing, axis=1)]) if missing else index))
        points = points[chosen]
    return groups


def last_centres(xyz: np.ndarray, groups: Groups) -> np.ndarray:
    """The (S, 3) points of the last set-abstraction level, in the units of `xyz`."""
    for centres, _ in groups:
        xyz = xyz[centres]
    return xyz


def ransac_rigid(source: np.ndarray, target: np.ndarray, threshold: float, iterations: int = 200,
                 seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """world_T_sensor from scene coordinates: RANSAC over 3-point rigid fits, then the fit of all inliers (within
    `threshold` metres); returns the transform and the inlier mask."""
    rng = np.random.default_rng(seed)
    best, count = np.ones(len(source), bool), 2
    for _ in range(iterations):
        transform = rigid_fit(*(points[rng.choice(len(source), 3, replace=False)] for points in (source, target)))
        inliers = np.linalg.norm(source @ transform[:3, :3].T + transform[:3, 3] - target, axis=1) <= threshold
        if inliers.sum() > count:
            best, count = inliers, inliers.sum()
    return rigid_fit(source[best], target[best]), best


SCENE_INLIER_M = 2.0  # metres: a scene coordinate this close to the fitted pose's is an inlier


def scene_poses(scene: np.ndarray, centres: np.ndarray, normalisation: PoseNormalisation) -> np.ndarray:
    """(B, 4, 4) world_T_sensor from (B, S, 3) normalised scene coordinates of (B, S, 3) centres in metres."""
    world = scene * normalisation.scale + np.asarray(normalisation.mean)
    return np.stack([ransac_rigid(c.astype(np.float64), w, SCENE_INLIER_M)[0] for c, w in zip(centres, world,
                                                                                             strict=True)])


def batch_groups(groups: list[Groups], device: torch.device | str = "cpu") -> list[tuple]:
    """Stack the groups of several clouds level by level into tensors."""
    def stack(arrays):
        return None if arrays[0] is None else torch.as_tensor(np.stack(arrays), dtype=torch.long, device=device)

    return [(stack([g[level][0] for g in groups]), stack([g[level][1] for g in groups]))
            for level in range(len(groups[0]))]


class SetAbstraction(nn.Module):
    def __init__(self, radius: float | None, in_channels: int, widths: tuple):
        super().__init__()
        self.radius = radius
        layers, channels = [], in_channels + 3
        for width in widths:
            layers += [nn.Conv2d(channels, width, 1), nn.BatchNorm2d(width), nn.ReLU()]
            channels = width
        self.mlp = nn.Sequential(*layers)

    def forward(self, xyz: torch.Tensor, features: torch.Tensor | None, centres_index: torch.Tensor,
                neighbours: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        rows = torch.arange(xyz.shape[0], device=xyz.device)[:, None]
        centres = xyz[rows, centres_index]  # (B, S, 3)
        if neighbours is None:  # Table 2's SA3: the MLP on each point, its coordinates beside its features
            grouped = centres[:, :, None]
            index = centres_index[..., None]
        else:
            grouped = (xyz[rows[..., None], neighbours] - centres[:, :, None]) / self.radius  # (B, S, K, 3)
            index = neighbours
        if features is not None:
            grouped = torch.cat([grouped, features[rows[..., None], index]], dim=-1)
        encoded = self.mlp(grouped.permute(0, 3, 1, 2))  # (B, C, S, K)
        return centres, encoded.max(dim=3).values.transpose(1, 2)  # (B, S, C)


class AttentionFeatures(nn.Module):
    """Eq. 1: F_L = Transformer(sigmoid(W2 ReLU(W1 F)) F), with a linear map to the transformer's width."""

    def __init__(self, channels: int, dim: int, heads: int):
        super().__init__()
        self.importance = nn.Sequential(nn.Linear(channels, channels), nn.ReLU(), nn.Linear(channels, channels),
                                        nn.Sigmoid())
        self.project = nn.Linear(channels, dim)
        self.transformer = nn.TransformerEncoderLayer(dim, heads, 2 * dim, dropout=0.0, batch_first=True)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.transformer(self.project(self.importance(features) * features))


class ResidualBlock(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, stride: int):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
            nn.BatchNorm2d(out_channels), nn.ReLU(),
            nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False), nn.BatchNorm2d(out_channels))
        self.shortcut = nn.Identity() if stride == 1 and in_channels == out_channels else nn.Sequential(
            nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False), nn.BatchNorm2d(out_channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.body(x) + self.shortcut(x))


class RangeBranch(nn.Module):
    """ResNet on the range image (stages of basic blocks, the first of each with stride 2); its last feature map
    as tokens, aligned to `dim` (linear), plus a learnt embedding of each token's place in the image (not in the
    paper: without it the max-pool after fusion cannot tell in which direction a feature was seen)."""

    def __init__(self, channels: tuple, blocks: tuple, dim: int, size: tuple[int, int]):
        super().__init__()
        layers, previous = [], 2
        height, width = size
        for channel, count in zip(channels, blocks, strict=True):
            for block in range(count):
                layers.append(ResidualBlock(previous, channel, 2 if block == 0 else 1))
                previous = channel
            height, width = (height + 1) // 2, (width + 1) // 2
        self.blocks = nn.Sequential(*layers)
        self.align = nn.Linear(previous, dim)
        self.position = nn.Parameter(torch.zeros(1, height * width, dim))

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.align(self.blocks(image).flatten(2).transpose(1, 2)) + self.position  # (B, H' W', dim)


def _branch(dim: int, hidden: int, dropout: float) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Dropout(dropout))


class Head(nn.Module):
    """A position and an orientation branch; with spatial classes, each also classifies (position cell, yaw
    bin) and its class probabilities gate its features; with anchors, the position branch also scores each
    anchor and its translation output is an offset from an anchor (see `AprNet.translation`)."""

    def __init__(self, dim: int, hidden: int, dropout: float, spatial_cells: int = 0, yaw_bins: int = 0,
                 anchors: int = 0):
        super().__init__()
        self.position_body, self.orientation_body = _branch(dim, hidden, dropout), _branch(dim, hidden, dropout)
        self.translation, self.rotation = nn.Linear(hidden, 3), nn.Linear(hidden, 3)
        self.anchor_scores = nn.Linear(hidden, anchors) if anchors else None
        self.classifies = spatial_cells > 0
        if self.classifies:
            self.position = nn.Linear(hidden, spatial_cells * spatial_cells)
            self.orientation = nn.Linear(hidden, yaw_bins)
            self.position_gate = nn.Linear(spatial_cells * spatial_cells, hidden)
            self.orientation_gate = nn.Linear(yaw_bins, hidden)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor] | None,
                                                 torch.Tensor | None]:
        """(B, 6) translation (or offset from an anchor) and log-quaternion, the position and yaw logits when the
        head classifies, and the anchor scores when it has anchors."""
        position, orientation = self.position_body(x), self.orientation_body(x)
        scores = None if self.anchor_scores is None else self.anchor_scores(position)
        logits = None
        if self.classifies:
            logits = (self.position(position), self.orientation(orientation))
            position = position * torch.sigmoid(self.position_gate(logits[0].softmax(dim=1)))
            orientation = orientation * torch.sigmoid(self.orientation_gate(logits[1].softmax(dim=1)))
        return torch.cat([self.translation(position), self.rotation(orientation)], dim=1), logits, scores


def spatial_labels(target: torch.Tensor, spatial_cells: int, yaw_bins: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Grid cell of the normalised x, y (in [-1, 1]) and yaw bin of the log-quaternion of (B, 6) targets."""
    cell = ((target[:, :2].clamp(-1.0, 1.0) + 1.0) / 2.0 * spatial_cells).long().clamp(max=spatial_cells - 1)
    half_angle = target[:, 3:].norm(dim=1, keepdim=True)
    axis = target[:, 3:] / half_angle.clamp_min(1e-12)
    w, (x, y, z) = torch.cos(half_angle[:, 0]), (torch.sin(half_angle) * axis).unbind(dim=1)
    yaw = torch.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    yaw_bin = ((yaw + math.pi) / (2.0 * math.pi) * yaw_bins).long().clamp(0, yaw_bins - 1)
    return cell[:, 0] * spatial_cells + cell[:, 1], yaw_bin


HEADS = ("point", "range", "fused")


class AprNet(nn.Module):
    def __init__(self, config: AprConfig = AprConfig()):
        super().__init__()
        self.config = config
        levels, channels = [], 0
        if config.point_backbone == "randla":
            for _, width, _ in config.randla_levels:
                levels.append(RandLALevel(channels, width))
                channels = width
        else:
            for _, radius, _, widths in config.set_abstraction:
                levels.append(SetAbstraction(radius, channels, widths))
                channels = widths[-1]
        self.levels = nn.ModuleList(levels)
        dim = config.feature_dim
        self.point_attention = AttentionFeatures(channels, dim, config.attention_heads)
        self.range_branch = RangeBranch(config.range_channels, config.range_blocks, dim,
                                        (config.range_height, config.range_width))
        self.point_to_range = nn.MultiheadAttention(dim, config.cross_attention_heads, batch_first=True)
        self.range_to_point = nn.MultiheadAttention(dim, config.cross_attention_heads, batch_first=True)
        self.gate = nn.Linear(2 * dim, dim)
        self.norm = nn.LayerNorm(dim)
        self.feed_forward = nn.Sequential(nn.Linear(dim, 2 * dim), nn.ReLU(), nn.Linear(2 * dim, dim))
        self.heads = nn.ModuleDict({name: Head(dim, config.head_hidden, config.head_dropout, config.spatial_cells,
                                               config.yaw_bins, config.anchors) for name in HEADS})
        # normalised anchor positions and the scale of the offsets from them; `set_anchors` fills them
        self.register_buffer("anchors", torch.zeros(config.anchors, 3))
        self.register_buffer("anchor_scale", torch.ones(()))
        if config.place_encoder:
            self.place = nn.Sequential(nn.Linear(config.place_dim, dim), nn.ReLU(), nn.Linear(dim, dim))
        self.alpha = nn.Parameter(torch.zeros(()))
        # translations are normalised to about +-1, so both terms start equal (PoseNet starts beta at -3 for metres)
        self.beta = nn.Parameter(torch.zeros(()))
        if config.scene_coordinates:
            self.scene_head = nn.Sequential(nn.Linear(dim, config.head_hidden), nn.ReLU(),
                                            nn.Linear(config.head_hidden, 3))
            self.gamma = nn.Parameter(torch.zeros(()))

    def forward(self, points: torch.Tensor, image: torch.Tensor, groups: list[tuple],
                place: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """(B, N, 3) points in metres, (B, 2, H, W) range images, their `batch_groups` and (B, place_dim) place
        descriptors where the config names a place encoder -> per head (B, 6): translation, log-quaternion."""
        xyz, features = points / self.config.point_scale, None
        for level, (centres, neighbours) in zip(self.levels, groups, strict=True):
            xyz, features = level(xyz, features, centres, neighbours)
        point_tokens = self.point_attention(features)  # (B, S, dim)
        range_tokens = self.range_branch(image)  # (B, T, dim)
        # eqs. 4-7: each modality queries the other
        point_fused = point_tokens + self.point_to_range(point_tokens, range_tokens, range_tokens,
                                                         need_weights=False)[0]
        range_fused = range_tokens + self.range_to_point(range_tokens, point_tokens, point_tokens,
                                                         need_weights=False)[0]
        outputs = self.pose_heads(point_fused.max(dim=1).values, range_fused.max(dim=1).values, place)
        if self.config.scene_coordinates:
            outputs["scene"] = self.scene_head(point_fused)  # (B, S, 3) normalised world x, y, z of each centre
        return outputs

    def place_only(self, place: torch.Tensor) -> dict[str, torch.Tensor]:
        """The heads' answers from the place descriptors alone (the point and range features zero): what
        `lidarplace.training.apr` warms the place pathway up on."""
        zero = torch.zeros(len(place), self.config.feature_dim, device=place.device)
        return self.pose_heads(zero, zero, place)

    def pose_heads(self, p: torch.Tensor, r: torch.Tensor, place: torch.Tensor | None) -> dict[str, torch.Tensor]:
        """Eqs. 8-10 on the pooled point and range features (each plus the place token, where there is one) and
        the three heads."""
        if self.config.place_encoder:
            known = self.place(place)
            p, r = p + known, r + known
        gate = torch.sigmoid(self.gate(torch.cat([p, r], dim=1)))  # eqs. 8-9
        fused = self.norm(gate * p + (1.0 - gate) * r)
        fused = fused + self.feed_forward(fused)  # eq. 10
        outputs = {}
        for name, features in (("point", p), ("range", r), ("fused", fused)):
            outputs[name], logits, scores = self.heads[name](features)
            if logits is not None:
                outputs[f"{name}_position"], outputs[f"{name}_orientation"] = logits
            if scores is not None:  # the offset from the best-scored anchor, made a translation
                outputs[f"{name}_anchors"] = scores
                outputs[f"{name}_offset"] = outputs[name][:, :3]
                outputs[name] = torch.cat([self.translation(scores.argmax(dim=1), outputs[name][:, :3]),
                                           outputs[name][:, 3:]], dim=1)
        return outputs

    def set_anchors(self, anchors: np.ndarray, scale: float) -> None:
        """Normalised (K, 3) anchor positions, and the normalised distance that an offset of 1 stands for."""
        self.anchors.copy_(torch.as_tensor(anchors, dtype=torch.float32))
        self.anchor_scale.fill_(float(scale))

    def translation(self, anchor: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
        return self.anchors[anchor] + offset * self.anchor_scale

    def nearest_anchor(self, translation: torch.Tensor) -> torch.Tensor:
        return torch.cdist(translation[:, :2], self.anchors[:, :2]).argmin(dim=1)

    def loss(self, outputs: dict[str, torch.Tensor], target: torch.Tensor,
             scene_target: torch.Tensor | None = None) -> torch.Tensor:
        """Eq. 11 per head with the shared learnable alpha and beta, summed over the heads (eq. 12), plus the
        cross-entropy of the position and yaw classes where the heads classify, plus the scene coordinates' L1
        error (normalised like the translations; learnable weight gamma) where the network regresses them."""
        total = torch.zeros((), dtype=target.dtype, device=target.device)
        if "scene" in outputs and scene_target is not None:
            error = (outputs["scene"] - scene_target).abs().sum(dim=2).mean()
            total = total + error * torch.exp(-self.gamma) + self.gamma
        classes = self.config.spatial_cells > 0
        if classes:
            cell, yaw_bin = spatial_labels(target, self.config.spatial_cells, self.config.yaw_bins)
        anchor = self.nearest_anchor(target[:, :3]) if self.config.anchors else None
        for name in HEADS:
            prediction = outputs[name]
            if anchor is not None:  # the offset from the right anchor, and which anchor is right
                prediction = torch.cat([self.translation(anchor, outputs[f"{name}_offset"]), prediction[:, 3:]], 1)
                total = total + nn.functional.cross_entropy(outputs[f"{name}_anchors"], anchor)
            translation = (prediction[:, :3] - target[:, :3]).abs().sum(dim=1).mean()
            rotation = (prediction[:, 3:] - target[:, 3:]).abs().sum(dim=1).mean()
            total = total + translation * torch.exp(-self.alpha) + self.alpha + rotation * torch.exp(-self.beta) \
                + self.beta
            if classes:
                total = total + nn.functional.cross_entropy(outputs[f"{name}_position"], cell) \
                    + nn.functional.cross_entropy(outputs[f"{name}_orientation"], yaw_bin)
        return total


def answer_head(config: AprConfig) -> str:
    """Which pose a model answers with: the scene-coordinate pose where it has one, else the fused head's."""
    return "scene" if config.scene_coordinates else "fused"


def head_spreads(head_poses: dict[str, np.ndarray]) -> np.ndarray:
    """(B, 2): the largest distance (m) and rotation angle (deg) between the poses the heads give."""
    pairs = [pose_errors(head_poses[a], head_poses[b]) for a, b in itertools.combinations(head_poses, 2)]
    return np.column_stack([np.max([position for position, _ in pairs], axis=0),
                            np.degrees(np.max([rotation for _, rotation in pairs], axis=0))])


def network_poses(net: AprNet, normalisation: PoseNormalisation, points: np.ndarray, images: np.ndarray,
                  groups: list[Groups], places: np.ndarray | None) -> dict[str, np.ndarray]:
    """Per head (and "scene"), the (B, 4, 4) poses the network gives for a batch of inputs."""
    device = next(net.parameters()).device
    net.eval()
    with torch.no_grad():
        outputs = net(torch.as_tensor(points, device=device), torch.as_tensor(images, device=device),
                      batch_groups(groups, device), None if places is None else torch.as_tensor(places, device=device))
    poses = {name: normalisation.poses(outputs[name].cpu().numpy()) for name in HEADS}
    if "scene" in outputs:
        centres = np.stack([last_centres(p, g) for p, g in zip(points, groups, strict=True)])
        poses["scene"] = scene_poses(outputs["scene"].cpu().numpy(), centres, normalisation)
    return poses


@dataclass
class PoseRegressor:
    """A trained APR with its map normalisation and confidence model: `predict(points) -> (world_T_query,
    confidence)`."""

    net: AprNet
    normalisation: PoseNormalisation
    info: dict = field(default_factory=dict)
    confidence: ConfidenceModel = ConfidenceModel()
    method = "apr-bica"

    @property
    def calibrated(self) -> bool:
        return self.confidence.calibrated

    @functools.cached_property
    def place_hash(self) -> str | None:
        """The config hash of the place encoder, so that a caller holding its descriptor can pass it (hashing
        the encoder's weights takes milliseconds: once per model, not per query)."""
        name = self.net.config.place_encoder
        return place_encoder(name).config_hash if name else None

    def head_poses(self, clouds: list[np.ndarray], places: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Per head (and "scene" where the model regresses scene coordinates), (B, 4, 4) world_T_sensor;
        `places` are the clouds' place descriptors where the caller has them."""
        return self._cropped_head_poses([cropped_cloud(cloud, self.net.config) for cloud in clouds], places)

    def _cropped_head_poses(self, clouds: list[np.ndarray], places: np.ndarray | None) -> dict[str, np.ndarray]:
        config = self.net.config
        inputs = [cropped_inputs(cloud, config) for cloud in clouds]
        groups = [sample_groups(i[0], config) for i in inputs]
        if places is None:
            places = place_descriptors(clouds, config)
        return network_poses(self.net, self.normalisation, np.stack([i[0] for i in inputs]),
                             np.stack([i[1] for i in inputs]), groups, places)

    def predict_batch(self, clouds: list[np.ndarray], places: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
        """The answer's poses and confidences; a scan that its sensor profile cannot have seen is refused."""
        config = self.net.config
        profile = get_sensor(config.sensor)
        cropped = [cropped_cloud(cloud, config) for cloud in clouds]
        for cloud in clouds:
            problem = scan_mismatch(cloud[::4] if len(cloud) >= 4000 else cloud, profile)
            if problem is not None:
                raise PoseModelError(f"the scan does not look like one of the pose model's sensor "
                                     f"({config.sensor}): {problem}; expected a scan from the sensor the model "
                                     "was trained on")
        poses = self._cropped_head_poses(cropped, places)
        spreads = head_spreads(poses)  # uncalibrated: exp(-position spread / 1 m)
        return poses[answer_head(config)], self.confidence(spreads) if self.calibrated else np.exp(-spreads[:, 0])

    def predict(self, points: np.ndarray, place: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """(world_T_query, confidence); `place` is the scan's place descriptor (`place_hash`'s encoder) if known."""
        poses, confidence = self.predict_batch([points], None if place is None else np.asarray(place)[None])
        return poses[0], float(confidence[0])


def load_apr(folder: str | os.PathLike) -> PoseRegressor:
    """A trained APR from its checkpoint folder (`lidarplace.training.apr` writes it), for inference."""
    folder = Path(folder)
    if not (folder / META).is_file() or not (folder / WEIGHTS).is_file():
        raise PoseModelError(f"{folder}: not an APR checkpoint; expected {META} and {WEIGHTS} (from `lidarplace "
                             "train-pose`)")
    try:
        meta = json.loads((folder / META).read_text())
        if meta.get("format") != FORMAT:
            raise PoseModelError(f"{folder}: APR checkpoint format {meta.get('format')!r}; expected "
                                 f"{FORMAT!r} (retrain it with `lidarplace train-pose`)")
        net = AprNet(AprConfig(**meta["config"]))
        net.load_state_dict(load_tensors((folder / WEIGHTS).read_bytes()))
        normalisation = PoseNormalisation(tuple(meta["normalisation"]["mean"]), meta["normalisation"]["scale"])
        confidence = ConfidenceModel(tuple(meta["confidence"]["coefficients"]), meta["confidence"]["position_m"],
                                     meta["confidence"]["orientation_deg"])
    except (json.JSONDecodeError, KeyError, TypeError, RuntimeError) as error:
        raise PoseModelError(f"{folder}: unreadable APR checkpoint ({error})") from None
    net.eval()
    regressor = PoseRegressor(net, normalisation, meta.get("training", {}), confidence)
    if regressor.place_hash != meta.get("place_encoder_hash"):
        raise PoseModelError(f"{folder}: trained on the descriptors of another {net.config.place_encoder!r} "
                             "encoder (its weights changed since); retrain it with `lidarplace train-pose`")
    return regressor
