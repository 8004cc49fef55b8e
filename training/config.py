"""What a training run is given (`TrainConfig`); free of torch, so that the CLI can show its defaults quickly."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import ConfigDict, Field

from lidarplace.config import Config
from lidarplace.training.augment import Augmentation


class TrainConfig(Config):
    """A metric-learning run of a learned encoder (`lidarplace train`; `lidarplace config show train`). A bad
    value raises pydantic's ValidationError."""

    model_config = ConfigDict(extra="forbid", frozen=False)

    encoder: Literal["bspr", "logpr"] = Field(description="encoder to train: bspr or logpr")
    sequences: list[Path] = Field(min_length=1, description="training sequences, or `lidarplace simulate` outputs")
    validation: list[Path] = Field([], description="validation sequences or simulate outputs; empty: validate on "
                                                   "the training frames")
    out: Path = Field(description="checkpoint folder: last epoch here, best validation recall@1 in OUT/best")
    epochs: int = Field(10, ge=1, description="epochs in all (a resumed run continues up to this number)")
    steps_per_epoch: int = Field(50, ge=1, description="batches per epoch")
    batch_size: int = Field(16, ge=4, description="frames per batch (half anchors, half their positives)")
    learning_rate: float = Field(1e-3, gt=0, description="AdamW learning rate")
    weight_decay: float = Field(1e-4, ge=0, description="AdamW weight decay")
    average_decay: float = Field(0.99, ge=0, lt=1, description="above 0: validate and save an exponential moving "
                                                               "average of the weights with this decay per step "
                                                               "(0.99: about the last 100 steps)")
    loss: Literal["triplet", "multi-similarity"] = Field("triplet", description="triplet (batch-hard; it trained "
                                                                                "better, docs/encoders.md) or "
                                                                                "multi-similarity")
    margin: float = Field(0.2, gt=0, description="triplet margin")
    branch_weight: float = Field(0.0, ge=0, description="weight of the same loss on each branch's own descriptor")
    match_weight: float = Field(1.0, ge=0, description="weight of the triplet loss on bspr's match maps "
                                                       "(re-ranking)")
    positive_radius: float = Field(3.0, gt=0, description="positives: same world, closer than this (m)")
    negative_radius: float = Field(20.0, gt=0, description="negatives: farther than this (m), or another world")
    coarse_weight: float = Field(1.0, ge=0, description="weight of the same losses again with the coarse radii, so "
                                                        "that places a few tens of metres apart stay closer than "
                                                        "farther ones")
    coarse_positive_radius: float = Field(25.0, gt=0, description="coarse positives: same world, closer than this "
                                                                  "(m)")
    coarse_negative_radius: float = Field(50.0, gt=0, description="coarse negatives: farther than this (m)")
    ordered_weight: float = Field(0.0, ge=0, description="weight of ordered triplets: of two frames of a world, the "
                                                         "one at least ordered_gap nearer the anchor (within the "
                                                         "coarse positive radius) ranks nearer")
    ordered_gap: float = Field(10.0, gt=0, description="ordered triplets: metres by which the far frame is farther")
    ordered_margin: float = Field(0.05, gt=0, description="ordered triplets: margin")
    revisit_gap: float = Field(30.0, ge=0, description="seconds: a positive from another session, or this much "
                                                       "earlier or later, is a revisit, which the sampler prefers")
    nearby_negatives: bool = Field(True, description="pair half the anchors with frames one to two negative radii "
                                                     "away, so that batches hold close negatives")
    one_world_batches: bool = Field(True, description="draw each batch's anchors from one world, so that its "
                                                      "negatives are other places of that world")
    balanced_worlds: bool = Field(False, description="with one-world batches, draw every world equally often "
                                                     "instead of by its number of frames (a short real drive among "
                                                     "simulated worlds)")
    validation_protocol: str = Field("pnv", description="across-sessions protocol of the validation recall@1")
    validation_queries_from: float = Field(0.0, ge=0, description="a validation sequence of one session (scored "
                                                                  "with kitti-logg3d) takes its queries from this "
                                                                  "many seconds after its first frame on, e.g. the "
                                                                  "revisits after the part sliced off for training")
    anchor_weight: float = Field(0.0, ge=0, description="weight of the squared distance of the weights from the "
                                                        "init checkpoint's, summed (L2-SP), which keeps a small "
                                                        "drive from pulling them far")
    patience: int = Field(0, ge=0, description="stop after this many epochs without a better validation score "
                                               "(0: run every epoch)")
    augmentation: Augmentation = Field(Augmentation(), description="augmentation of the prepared clouds")
    network: dict[str, Any] = Field({}, description="architecture options of the encoder (`lidarplace config show "
                                                    "bspr` or `logpr`, under network), e.g. {\"dim\": 128}")
    preprocess: dict[str, Any] = Field({}, description="preprocessing options of the encoder (under preprocess), "
                                                       "e.g. {\"points\": 512}")
    init: Path | None = Field(None, description="start from this checkpoint instead of random weights (with its "
                                                "architecture and preprocessing: network is refused, preprocess "
                                                "only takes the encoder's view options, e.g. fov_deg=70.4 for bspr)")
    cache: Path | None = Field(None, description="folder of prepared clouds, shared between runs (default: "
                                                 "OUT/cache)")
    device: str = Field("cpu", description="cpu or cuda (cuda:N)")
    seed: int = Field(0, description="seed of the batch draws and augmentation")
    resume: bool = Field(True, description="continue from OUT/train_state.pt when it exists")
    progress: bool = Field(True, description="draw progress bars")
