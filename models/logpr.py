"""`logpr`: a LiDAR(-camera) descriptor after LoG-PR.

- LiDAR: `points` drawn from the prepared cloud by farthest-point sampling; PointNet point features and
  sparse-voxel features (a MinkLoc3D-like sparse U-Net over the voxels of the whole prepared cloud, handed
  to the points in them) of equal width, added; a self-attention transformer over the points; GeM pooling;
  batch norm; a linear projection to `dim`.
  - The whole prepared cloud in the U-Net (version 5, `whole_cloud`): up to `max_voxels` (8192) prepared
    points instead of the `points` (1024) sampled ones, so the convolutions see whole surfaces. With the
    loss radii of bspr and its 24 training worlds it is version 5 (docs/experiments/2026-12-24-logpr-whole-cloud.md
    has its figures against version 4); `whole_cloud=False` gives
    version 4's U-Net over the sampled points.
  - Invariant to yaw (version 4, `sectors`): the voxels are cylindrical, `sectors` azimuth sectors by 1 m of
    range by 1 m of height, and the sparse convolutions wrap around the azimuth; the PointNet sees range and
    height, not x and y. A yaw of an even number of sectors leaves the descriptor unchanged (other yaws
    nearly so); `sectors=0` gives version 3's Cartesian voxels and xyz.
  - Farthest-point sampling (version 4): with points drawn at random, the descriptor hung on which were
    drawn (two draws from one scan were nearly as far apart as two places). On the validation worlds the two
    changes of version 4 raised kitti-logg3d recall@1 from 41.9% to 57.9% and then 68.3% at 30 epochs
    (docs/encoders.md).
  - The PointNet sees sines and cosines of its coordinates at wavelengths of 1 to 128 m (version 3). On raw
    xyz, the LayerNorm after its first linear map keeps little but the point's direction: untrained, the
    features of points at r and 1.5 r in one direction had a cosine of 0.98-0.997.
  - The batch norm (version 2) takes out the large component that GeM over positive features shares
    between all scans (cosine 0.998-1.000 between frames of one session, untrained); without it,
    batch-hard triplet training collapsed every descriptor onto one vector (docs/encoders.md).
- Camera (optional, `camera=True`): a small ResNet18-like network (stem and four residual stages, one
  basic block each) with GeM on the RGB image, fused with the LiDAR features by hierarchical
  cross-attention: the LiDAR descriptor attends to the image's feature-map tokens, the image descriptor
  attends to the LiDAR point tokens (two cross-attention submodules, each with residual, feed-forward and
  norms), and the two results are concatenated and projected to `dim`.
- Without an image (or with `camera=False`) the LiDAR-only descriptor is returned.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import Field
from torch import nn

from lidarplace.config import Config
from lidarplace.models.encoder import Description, EncoderError
from lidarplace.models.layers import AttentionBlock, GeM, SparseUNet, mlp, voxel_point_features
from lidarplace.models.learned import LearnedEncoder, Preprocess
from lidarplace.scans.preprocess import farthest_point_sample


class LogprPreprocess(Preprocess):
    """logpr's preprocessing: the shared steps with a budget of 1024 sampled points."""

    points: int = Field(1024, description="points the PointNet and the transformer see, by farthest-point sampling")


class LogprNetwork(Config):
    """logpr's architecture options (the config's `network`)."""

    error: ClassVar[type[Exception]] = EncoderError
    unknown: ClassVar[str] = "unknown logpr option(s) {keys}; expected some of {fields}"

    dim: int = Field(256, description="length of the descriptor")
    width: int = Field(64, description="width of the point and voxel features and of the transformer")
    layers: int = Field(2, description="self-attention layers over the points")
    heads: int = Field(4, description="attention heads")
    conv_voxel: float = Field(1.0, description="metres: voxel of the sparse U-Net")
    voxel_width: int = Field(32, description="channels of the sparse U-Net")
    # int | float: the network says what a sector count must be (even), for 1.5 as for 127
    sectors: int | float = Field(128, description="azimuth sectors of the cylindrical voxels (even: the U-Net "
                                                  "halves them); 0: Cartesian voxels and xyz (version 3)")
    whole_cloud: bool = Field(True, description="the U-Net sees the whole prepared cloud, not only the sampled "
                                                "points (version 5)")
    camera: bool = Field(False, description="a camera branch fused by cross-attention (encode with images)")
    image_size: tuple[int, int] = Field((128, 384), description="(height, width) the camera image is resized to")
    image_width: int = Field(16, description="channels of the camera branch's first stage")


LOGPR_DEFAULTS = LogprNetwork().model_dump(mode="json")


class BasicBlock(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride, 1, bias=False)
        self.norm1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False)
        self.norm2 = nn.BatchNorm2d(out_channels)
        self.shortcut = nn.Identity() if stride == 1 and in_channels == out_channels else nn.Sequential(
            nn.Conv2d(in_channels, out_channels, 1, stride, bias=False), nn.BatchNorm2d(out_channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(y)) + self.shortcut(x))


class ImageBranch(nn.Module):
    """ResNet18's layout (7x7 stem, max-pool, four stages) at a fraction of its widths; returns the last
    feature map as tokens (B, HW, C)."""

    def __init__(self, width: int):
        super().__init__()
        widths = [width, 2 * width, 4 * width, 8 * width]
        self.stem = nn.Sequential(nn.Conv2d(3, width, 7, 2, 3, bias=False), nn.BatchNorm2d(width), nn.ReLU(),
                                  nn.MaxPool2d(3, 2, 1))
        self.stages = nn.Sequential(*[BasicBlock(low, high, 1 if i == 0 else 2)
                                      for i, (low, high) in enumerate(zip([width] + widths[:-1], widths, strict=True))])
        self.out_channels = widths[-1]

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.stages(self.stem(image)).flatten(2).transpose(1, 2)


WAVELENGTHS = 2.0 ** np.arange(8)  # metres


def fourier_features(points: torch.Tensor) -> torch.Tensor:
    """(..., C) coordinates to (..., 2 * C * len(WAVELENGTHS)) sines and cosines, which keep range as well as
    direction."""
    phases = points[..., None] * torch.as_tensor(2 * np.pi / WAVELENGTHS, dtype=points.dtype, device=points.device)
    return torch.cat([phases.sin(), phases.cos()], -1).flatten(-2)


class LoGPRNet(nn.Module):
    def __init__(self, dim: int, width: int, layers: int, heads: int, conv_voxel: float, voxel_width: int,
                 sectors: int, whole_cloud: bool, camera: bool, image_size: list[int], image_width: int):
        super().__init__()
        if int(sectors) != sectors or sectors < 0 or sectors % 2:
            raise EncoderError(f"sectors must be 0 (Cartesian voxels) or an even number of azimuth sectors (the "
                               f"sparse U-Net halves them), got {sectors!r}")
        self.conv_voxel, self.sectors, self.whole_cloud = conv_voxel, int(sectors), whole_cloud
        self.pointnet = mlp((4 if sectors else 6) * len(WAVELENGTHS), width // 2, width)
        self.voxel_embed = mlp(3, voxel_width)
        self.unet = SparseUNet(voxel_width, voxel_width, width)
        self.transformer = nn.ModuleList([AttentionBlock(width, heads) for _ in range(layers)])
        self.gem = GeM()
        self.pooled_norm = nn.BatchNorm1d(width)
        self.lidar_head = nn.Linear(width, dim)
        self.camera = camera
        if camera:
            self.image = ImageBranch(image_width)
            channels = self.image.out_channels
            self.image_gem = GeM()
            self.point_tokens = nn.Linear(width, channels)
            self.lidar_query = nn.Linear(width, channels)
            self.lidar_to_image = AttentionBlock(channels, heads)
            self.image_to_lidar = AttentionBlock(channels, heads)
            self.fused_head = nn.Linear(2 * channels, dim)

    def point_features(self, points: torch.Tensor) -> torch.Tensor:
        if self.sectors:
            points = torch.stack([torch.linalg.vector_norm(points[..., :2], dim=-1), points[..., 2]], -1)
        return self.pointnet(fourier_features(points))

    def voxel_grid(self, points: torch.Tensor) -> torch.Tensor:
        """Points in voxel units: x, y, z; or, with `sectors`, azimuth sector, range, height, so that a yaw
        moves the first coordinate only."""
        if not self.sectors:
            return points / self.conv_voxel
        azimuth = torch.remainder(torch.atan2(points[..., 1], points[..., 0]), 2 * np.pi) * (self.sectors / (2 * np.pi))
        return torch.stack([azimuth, torch.linalg.vector_norm(points[..., :2], dim=-1) / self.conv_voxel,
                            points[..., 2] / self.conv_voxel], -1)

    def lidar_tokens(self, points: torch.Tensor, cloud: torch.Tensor | None = None) -> torch.Tensor:
        """The transformer's output per point; with the whole prepared `cloud`, the sparse U-Net runs over its
        voxels and each point takes the feature of the voxel it lies in."""
        voxel_points = points if cloud is None else torch.cat([cloud, points], 1)
        voxel_feats = voxel_point_features(self.voxel_grid(voxel_points), self.voxel_embed, self.unet,
                                           self.sectors or None)
        tokens = self.point_features(points) + voxel_feats[:, -points.shape[1]:]
        for block in self.transformer:
            tokens = block(tokens)
        return tokens

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, Any]:
        tokens = self.lidar_tokens(batch["points"], batch["cloud"] if self.whole_cloud else None)
        pooled = self.pooled_norm(self.gem(F.relu(tokens)))
        lidar = F.normalize(self.lidar_head(pooled), dim=1)
        if "image" not in batch:
            return {"descriptor": lidar, "branches": []}
        if not self.camera:
            raise EncoderError("this logpr network has no camera branch (camera=False); encode without images")
        image_tokens = self.image(batch["image"])
        image_global = self.image_gem(F.relu(image_tokens))[:, None]
        lidar_global = self.lidar_query(pooled)[:, None]
        lidar_fused = self.lidar_to_image(lidar_global, image_tokens)[:, 0]
        image_fused = self.image_to_lidar(image_global, self.point_tokens(tokens))[:, 0]
        fused = F.normalize(self.fused_head(torch.cat([lidar_fused, image_fused], 1)), dim=1)
        return {"descriptor": fused, "branches": [lidar]}


class LoGPR(LearnedEncoder):
    name = "logpr"
    version = "5"
    network_config = LogprNetwork
    preprocess_config = LogprPreprocess

    def build_network(self, network: dict[str, Any]) -> nn.Module:
        return LoGPRNet(**network)

    def network_inputs(self, cloud: np.ndarray, seed: int) -> dict[str, np.ndarray]:
        inputs = {"points": farthest_point_sample(cloud, self.preprocess["points"], seed, check_input=False)}
        if self.config["network"]["whole_cloud"]:
            # repeated up to a fixed size so that scans batch (a repeated point counts twice in its voxel's mean)
            inputs["cloud"] = np.resize(cloud, (self.preprocess["max_voxels"], 3))
        return inputs

    def image_input(self, image: np.ndarray) -> np.ndarray:
        """(3, H, W) float32 in [0, 1] at the configured size, from an (H, W, 3) uint8 or float RGB image."""
        array = np.asarray(image)
        if array.ndim != 3 or array.shape[2] != 3:
            raise EncoderError(f"expected an RGB image of shape (H, W, 3), got shape {array.shape}")
        tensor = torch.from_numpy(array.astype(np.float32) / (255.0 if array.dtype == np.uint8 else 1.0))
        resized = F.interpolate(tensor.permute(2, 0, 1)[None], size=tuple(self.config["network"]["image_size"]),
                                mode="bilinear", align_corners=False)
        return resized[0].numpy()

    def describe_with_images(self, clouds: Sequence[np.ndarray], images: Sequence[np.ndarray]) -> list[Description]:
        """Descriptors fused from each scan and its camera image (needs a network trained with camera=True)."""
        if len(clouds) != len(images):
            raise EncoderError(f"{len(clouds)} scans but {len(images)} images; expected one image per scan")
        if not self.config["network"]["camera"]:
            raise EncoderError("this logpr encoder has no camera branch (camera=False); use describe()")
        samples = [self.network_inputs(self.prepare(points), self.preprocess["seed"])
                   | {"image": self.image_input(image)} for points, image in zip(clouds, images, strict=True)]
        with torch.inference_mode():
            vectors = self.network(self.collate(samples))["descriptor"].float().cpu().numpy()
        return [Description(vector=vector) for vector in vectors]
