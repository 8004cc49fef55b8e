"""What a training run is given (`TrainConfig`); free of torch, so that the CLI can show its defaults quickly."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from lidarplace.training.augment import Augmentation


class TrainConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    encoder: Literal["bspr", "logpr"]
    sequences: list[Path] = Field(min_length=1)
    validation: list[Path] = []  # empty: validate on the training frames
    out: Path
    epochs: int = Field(10, ge=1)
    steps_per_epoch: int = Field(50, ge=1)
    batch_size: int = Field(16, ge=4)
    learning_rate: float = Field(1e-3, gt=0)
    weight_decay: float = Field(1e-4, ge=0)
    average_decay: float = Field(0.99, ge=0, lt=1)  # > 0: validate and save an exponential moving average
    loss: Literal["triplet", "multi-similarity"] = "triplet"  # trained better in docs/encoders.md
    margin: float = Field(0.2, gt=0)
    branch_weight: float = Field(0.0, ge=0)  # weight of the same loss on each branch's own descriptor
    match_weight: float = Field(1.0, ge=0)  # weight of the triplet loss on match maps (bspr's re-ranking)
    positive_radius: float = Field(3.0, gt=0)
    negative_radius: float = Field(20.0, gt=0)
    coarse_weight: float = Field(1.0, ge=0)  # weight of the same losses at the coarse radii below
    coarse_positive_radius: float = Field(25.0, gt=0)
    coarse_negative_radius: float = Field(50.0, gt=0)
    ordered_weight: float = Field(0.0, ge=0)  # weight of ordered triplets within the coarse positive radius
    ordered_gap: float = Field(10.0, gt=0)  # metres by which an ordered triplet's far frame is farther
    ordered_margin: float = Field(0.05, gt=0)
    revisit_gap: float = Field(30.0, ge=0)
    nearby_negatives: bool = True
    one_world_batches: bool = True
    balanced_worlds: bool = False  # one-world batches draw every world equally often, not by its frame count
    validation_protocol: str = "pnv"
    validation_queries_from: float = Field(0.0, ge=0)  # within-sequence validation: queries from this second on
    augmentation: Augmentation = Augmentation()
    network: dict[str, Any] = {}  # architecture options of the encoder
    preprocess: dict[str, Any] = {}
    init: Path | None = None  # start from this checkpoint instead of random weights
    cache: Path | None = None  # prepared clouds (default: out/cache)
    device: str = "cpu"
    seed: int = 0
    resume: bool = True
    progress: bool = True
