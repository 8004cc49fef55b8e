"""The APR's configuration and its named presets, apart from the network so that reading or checking one
needs no torch (`lidarplace.models.apr` holds the network; docs/pose.md the presets' sources)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

from lidarplace.models.pose_common import PoseModelError
from lidarplace.scans.sensors import get_sensor

BACKBONES = ("pointnet++", "randla")


class AprError(PoseModelError):
    """A bad APR configuration or training setting (the APR's own); what any pose model may refuse is a
    `PoseModelError`. The message says what was expected."""


@dataclass(frozen=True)
class AprConfig:
    points: int = 1024  # farthest-point sampled from the cloud voxelised at `sample_voxel`
    sample_voxel: float = 0.3  # metres; 0 samples from every point (slow: 1 s for 1024 of 120k points)
    point_scale: float = 80.0  # the PointNet++ sees metres / point_scale; radii are in those units
    # (centres, ball radius, neighbours, MLP widths) per set-abstraction level; radius and neighbours None: the
    # MLP runs on each point of the level before (as many centres as it has), its coordinates beside its features
    set_abstraction: tuple = ((256, 0.025, 16, (32, 32, 64)), (64, 0.05, 16, (64, 64, 128)),
                              (64, None, None, (128, 256)))
    # "pointnet++" (APR-BiCA's, `set_abstraction`) or "randla" (RandLALoc's: random sampling, LocSE, attentive
    # pooling, dilated residual blocks; `randla_levels` of (neighbours, width, decimation); `lidarplace.models.randla`)
    point_backbone: str = "pointnet++"
    randla_levels: tuple = ((16, 32, 4), (16, 128, 4))
    feature_dim: int = 128
    attention_heads: int = 4  # the transformer of eq. 1
    cross_attention_heads: int = 4  # eqs. 4-7
    range_height: int = 32
    range_width: int = 256
    range_channels: tuple = (16, 32, 64, 128)  # one ResNet stage each, stride 2
    range_blocks: tuple = (1, 1, 1, 1)  # residual blocks per stage (ResNet34: 3, 4, 6, 3)
    # the range image is projected from this many points drawn from the cropped cloud (0: all), at inference as
    # in training, where a cached frame is re-projected after each augmentation
    range_points: int = 16384
    head_hidden: int = 128
    head_dropout: float = 0.0
    sensor: str = "hdl64"
    max_range: float = 80.0
    # a pretrained place feature, as APR-BiCA starts from a pre-trained ResNet34 (section 3.2): the descriptor of
    # this encoder (bundled weights, frozen) enters the heads as a token; "" leaves it out (docs/pose.md)
    place_encoder: str = "bspr"
    place_dim: int = 256
    # PELoc-style scene coordinates beside APR-BiCA's heads: a head on the fused point tokens regresses the world
    # coordinates of their centres (dense supervision: one target per token, not one per scan), and the pose
    # follows from them by RANSAC and a rigid fit; where on, the query's APR answer is that pose (docs/pose.md)
    scene_coordinates: bool = False
    # anchor classification: each head also picks one of `anchors` positions spread along the training trajectory
    # (the trainer sets them, `TrainingConfig.anchor_spacing` apart) and regresses its offset from it; the
    # translation is that anchor plus the offset (docs/pose.md); 0 regresses the translation directly, as the paper
    anchors: int = 0
    # STCLoc / RandLALoc spatial regularisation: each head also classifies the position into a grid of
    # spatial_cells x spatial_cells over the normalised map and the yaw into yaw_bins, and those class
    # probabilities gate its regression features; 0 turns it off
    spatial_cells: int = 0
    yaw_bins: int = 0

    def __post_init__(self):
        levels = []
        for level in self.set_abstraction:
            try:
                centres, radius, neighbours, widths = level
                levels.append((int(centres), None if radius is None else float(radius),
                               None if neighbours is None else int(neighbours), tuple(int(w) for w in widths)))
            except (TypeError, ValueError):
                raise AprError(f"a set-abstraction level is (centres, radius, neighbours, widths), got {level}") \
                    from None
        previous = self.points
        for index, (centres, radius, neighbours, widths) in enumerate(levels):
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
        try:
            randla = tuple((int(k), int(w), int(d)) for k, w, d in self.randla_levels)
        except (TypeError, ValueError):
            raise AprError(f"randla_levels are (neighbours, width, decimation) each, got {self.randla_levels}") \
                from None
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
        object.__setattr__(self, "set_abstraction", tuple(levels))
        object.__setattr__(self, "randla_levels", randla)
        object.__setattr__(self, "range_channels", tuple(int(c) for c in self.range_channels))
        object.__setattr__(self, "range_blocks", tuple(int(c) for c in self.range_blocks))

    @property
    def point_levels(self) -> int:
        """Levels of the point backbone, each one (centres, neighbours) of `sample_groups`."""
        return len(self.randla_levels if self.point_backbone == "randla" else self.set_abstraction)

    def as_dict(self) -> dict:
        return asdict(self)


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
    return replace(PRESETS[name], **fields)
