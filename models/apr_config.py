"""The APR's configuration and its named presets, apart from the network so that reading or checking one
needs no torch (`lidarplace.models.apr` holds the network; docs/pose.md the presets' sources)."""

from __future__ import annotations

from typing import ClassVar

from pydantic import Field, model_validator

from lidarplace.config import Config
from lidarplace.models.pose_common import PoseModelError
from lidarplace.scans.sensors import get_sensor

BACKBONES = ("pointnet++", "randla")


class AprError(PoseModelError):
    """A bad APR configuration or training setting (the APR's own); what any pose model may refuse is a
    `PoseModelError`. The message says what was expected."""


class AprConfig(Config):
    """The APR's sizes and options (`lidarplace config show train-pose-apr`, under `model`)."""

    error: ClassVar[type[Exception]] = AprError

    points: int = Field(1024, description="points farthest-point sampled from the cloud voxelised at sample_voxel")
    sample_voxel: float = Field(0.3, description="metres; 0 samples from every point (slow: 1 s for 1024 of 120k "
                                                 "points)")
    point_scale: float = Field(80.0, description="the PointNet++ sees metres / point_scale; radii are in those units")
    set_abstraction: tuple[tuple[int, float | None, int | None, tuple[int, ...]], ...] = Field(
        ((256, 0.025, 16, (32, 32, 64)), (64, 0.05, 16, (64, 64, 128)), (64, None, None, (128, 256))),
        description="(centres, ball radius, neighbours, MLP widths) per set-abstraction level; radius and neighbours "
                    "none: the MLP runs on each point of the level before (as many centres as it has), its "
                    "coordinates beside its features")
    point_backbone: str = Field("pointnet++", description="pointnet++ (APR-BiCA's, set_abstraction) or randla "
                                                          "(RandLALoc's: random sampling, LocSE, attentive pooling, "
                                                          "dilated residual blocks; randla_levels)")
    randla_levels: tuple[tuple[int, int, int], ...] = Field(((16, 32, 4), (16, 128, 4)),
                                                            description="(neighbours, width, decimation) per RandLA "
                                                                        "level")
    feature_dim: int = Field(128, description="width of the point and range tokens and of the fused features")
    attention_heads: int = Field(4, description="heads of the transformer (APR-BiCA eq. 1)")
    cross_attention_heads: int = Field(4, description="heads of the bidirectional cross-attention (eqs. 4-7)")
    range_height: int = Field(32, description="rows of the range image")
    range_width: int = Field(256, description="columns of the range image")
    range_channels: tuple[int, ...] = Field((16, 32, 64, 128), description="channels of the range ResNet's stages, "
                                                                           "one stride-2 stage each")
    range_blocks: tuple[int, ...] = Field((1, 1, 1, 1), description="residual blocks per stage (ResNet34: 3, 4, 6, 3)")
    range_points: int = Field(16384, description="the range image is projected from this many points drawn from the "
                                                 "cropped cloud (0: all), at inference as in training, where a cached "
                                                 "frame is re-projected after each augmentation")
    head_hidden: int = Field(128, description="hidden width of the pose heads")
    head_dropout: float = Field(0.0, description="dropout rate of the pose heads, in [0, 1)")
    sensor: str = Field("hdl64", description="sensor profile of the scans (its range image and field of view)")
    max_range: float = Field(80.0, description="metres: points farther away are cropped")
    place_encoder: str = Field("bspr", description="a pretrained place feature, as APR-BiCA starts from a "
                                                   "pre-trained ResNet34 (section 3.2): the descriptor of this "
                                                   "encoder (bundled weights, frozen) enters the heads as a token; "
                                                   "empty leaves it out (docs/pose.md)")
    place_dim: int = Field(256, description="length of the place encoder's descriptor")
    scene_coordinates: bool = Field(False, description="PELoc-style scene coordinates beside APR-BiCA's heads: a head "
                                                       "on the fused point tokens regresses the world coordinates of "
                                                       "their centres, and the pose follows from them by RANSAC and "
                                                       "a rigid fit; where on, the query's APR answer is that pose "
                                                       "(docs/pose.md)")
    anchors: int = Field(0, description="anchor classification: each head also picks one of this many positions "
                                        "spread along the training trajectory (the trainer sets them, "
                                        "anchor_spacing apart) and regresses its offset from it; 0 regresses the "
                                        "translation directly, as the paper")
    spatial_cells: int = Field(0, description="STCLoc / RandLALoc spatial regularisation: each head also classifies "
                                              "the position into a grid of spatial_cells x spatial_cells over the "
                                              "normalised map (and the yaw into yaw_bins), and those class "
                                              "probabilities gate its regression features; 0 turns it off")
    yaw_bins: int = Field(0, description="yaw classes of the spatial regularisation (with spatial_cells; 0: off)")

    @model_validator(mode="after")
    def _check(self) -> AprConfig:
        levels = self.set_abstraction
        previous = self.points
        for index, (centres, radius, neighbours, widths) in enumerate(levels):
            level = levels[index]
            pointwise = radius is None
            if not widths or min(widths) < 1 or centres < 1 or (pointwise != (neighbours is None)) \
                    or (not pointwise and (radius <= 0 or neighbours < 1)):
                raise AprError(f"set_abstraction level {index + 1}: expected positive (centres, radius, neighbours, "
                               f"widths), or (centres, None, None, widths), got {level}")
            if centres > previous or (pointwise and centres != previous):
                raise AprError(f"set_abstraction level {index + 1}: {centres} centres; centres must not grow from "
                               f"level to level nor exceed `points`, and a level without a radius keeps the "
                               f"{previous} points of the one before")
            previous = centres
        if not levels:
            raise AprError("set_abstraction needs at least one level")
        if self.point_backbone not in BACKBONES:
            raise AprError(f"unknown point_backbone {self.point_backbone!r}; expected one of {', '.join(BACKBONES)}")
        randla = self.randla_levels
        if not randla or min(min(level) for level in randla) < 1:
            raise AprError(f"randla_levels need at least one level of positive (neighbours, width, decimation), got "
                           f"{self.randla_levels}")
        if (self.spatial_cells == 0) != (self.yaw_bins == 0) or min(self.spatial_cells, self.yaw_bins) < 0 \
                or 0 < self.spatial_cells < 2 or 0 < self.yaw_bins < 2:
            raise AprError(f"spatial_cells and yaw_bins are both 0 (off) or both at least 2, got "
                           f"{self.spatial_cells} and {self.yaw_bins}")
        for heads, name in ((self.attention_heads, "attention_heads"),
                            (self.cross_attention_heads, "cross_attention_heads")):
            if heads < 1 or self.feature_dim % heads:
                raise AprError(f"feature_dim {self.feature_dim} must be a multiple of {name} {heads}")
        if len(self.range_channels) != len(self.range_blocks) or min(self.range_blocks, default=0) < 1:
            raise AprError(f"range_blocks {self.range_blocks} needs one positive count per stage of "
                           f"range_channels {self.range_channels}")
        if self.anchors < 0 or (self.anchors and self.spatial_cells):
            raise AprError(f"anchors must be at least 0 and cannot go with spatial_cells, got {self.anchors}")
        if not (self.point_scale > 0 and self.max_range > 0 and self.sample_voxel >= 0 and self.range_points >= 0
                and 0 <= self.head_dropout < 1):
            raise AprError("point_scale and max_range must be positive, sample_voxel and range_points at least 0, "
                           "head_dropout in [0, 1)")
        get_sensor(self.sensor)  # an unknown profile is refused here, with the names it could be
        return self

    @property
    def point_levels(self) -> int:
        """Levels of the point backbone, each one (centres, neighbours) of `sample_groups`."""
        return len(self.randla_levels if self.point_backbone == "randla" else self.set_abstraction)

    def as_dict(self) -> dict:
        return self.model_dump()


PRESETS = {
    "cpu": AprConfig(),
    # APR-BiCA: 4096 points by farthest-point sampling; Table 2's PointNet++; transformer 512-d with 4 heads,
    # bidirectional cross-attention 512-d with 8 heads; ResNet34 on the range image of every point within 80 m
    # (section 4.2). The range image size and the dropout rate are not in the paper: 64 x 720 is HypLiLoc's, the
    # lineage Table 2 comes from
    "paper": AprConfig(points=4096, sample_voxel=0.1, point_scale=80.0,
                       set_abstraction=((384, 0.2, 24, (64, 64, 128)), (64, 0.4, 48, (128, 128, 256)),
                                        (64, None, None, (256, 512, 1024))),
                       feature_dim=512, attention_heads=4, cross_attention_heads=8, range_height=64,
                       range_width=720, range_channels=(64, 128, 256, 512), range_blocks=(3, 4, 6, 3),
                       range_points=0, head_hidden=512, head_dropout=0.1),
}


def preset(name: str, **fields) -> AprConfig:
    """A named preset with some fields replaced (e.g. the sensor)."""
    if name not in PRESETS:
        raise AprError(f"unknown APR preset {name!r}; expected one of {', '.join(PRESETS)}")
    return PRESETS[name].updated(**fields)
