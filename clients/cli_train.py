"""`lidarplace train`: train a learned encoder (bspr, logpr) on sequences with poses."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from pydantic import ValidationError

from lidarplace.clients.errors import INPUT_ERRORS
from lidarplace.clients.options import encoder_options
from lidarplace.evaluation.protocols import ProtocolError
from lidarplace.models.encoder import EncoderError
from lidarplace.scans.sequence import SequenceError
from lidarplace.training.augment import Augmentation
from lidarplace.training.config import TrainConfig

TRAIN_ERRORS = (EncoderError, ProtocolError, SequenceError, *INPUT_ERRORS)
TRAINER = {name: field.default for name, field in TrainConfig.model_fields.items()}  # the options' defaults


def train(
    encoder: str = typer.Option(..., help="Encoder to train: bspr or logpr."),
    sequences: list[Path] = typer.Option(..., help="Training sequence, or `lidarplace simulate` output (repeatable)."),
    out: Path = typer.Option(..., help="Checkpoint folder: last epoch here, best validation recall@1 in OUT/best."),
    validation: list[Path] = typer.Option([], help="Validation sequence or simulate output (repeatable; default: "
                                                   "the training frames)."),
    epochs: int = typer.Option(TRAINER["epochs"], help="Epochs in all (a resumed run continues up to this number)."),
    steps_per_epoch: int = typer.Option(TRAINER["steps_per_epoch"], help="Batches per epoch."),
    batch_size: int = typer.Option(TRAINER["batch_size"],
                                   help="Frames per batch (half anchors, half their positives)."),
    learning_rate: float = typer.Option(TRAINER["learning_rate"], help="AdamW learning rate."),
    average_decay: float = typer.Option(TRAINER["average_decay"],
                                        help="Above 0: validate and save an exponential moving average of the weights "
                                             "with this decay per step (0.99: about the last 100 steps)."),
    loss: str = typer.Option(TRAINER["loss"],
                             help="triplet (batch-hard; default, it trained better) or multi-similarity."),
    margin: float = typer.Option(TRAINER["margin"], help="Triplet margin."),
    branch_weight: float = typer.Option(TRAINER["branch_weight"],
                                        help="Weight of the loss on each branch's own descriptor."),
    match_weight: float = typer.Option(TRAINER["match_weight"],
                                       help="Weight of the triplet loss on bspr's match maps (re-ranking)."),
    positive_radius: float = typer.Option(TRAINER["positive_radius"],
                                          help="Positives: same world, closer than this (m)."),
    negative_radius: float = typer.Option(TRAINER["negative_radius"],
                                          help="Negatives: farther than this (m), or another world."),
    coarse_weight: float = typer.Option(TRAINER["coarse_weight"],
                                        help="Weight of the same losses again with the coarse radii, so that places a "
                                             "few tens of metres apart stay closer than farther ones."),
    coarse_positive_radius: float = typer.Option(TRAINER["coarse_positive_radius"],
                                                 help="Coarse positives: same world, closer than this (m)."),
    coarse_negative_radius: float = typer.Option(TRAINER["coarse_negative_radius"],
                                                 help="Coarse negatives: farther than this (m)."),
    ordered_weight: float = typer.Option(TRAINER["ordered_weight"],
                                         help="Weight of ordered triplets: of two frames of a world, the one at least "
                                              "--ordered-gap nearer the anchor (within the coarse positive radius) "
                                              "ranks nearer."),
    ordered_gap: float = typer.Option(TRAINER["ordered_gap"], help="Ordered triplets: metres nearer (m)."),
    ordered_margin: float = typer.Option(TRAINER["ordered_margin"], help="Ordered triplets: margin."),
    nearby_negatives: bool = typer.Option(TRAINER["nearby_negatives"],
                                          help="Pair half the anchors with frames one to two negative radii away, so "
                                               "that batches hold close negatives."),
    one_world_batches: bool = typer.Option(TRAINER["one_world_batches"],
                                           help="Draw each batch's anchors from one world, so that its negatives are "
                                                "other places of that world."),
    balanced_worlds: bool = typer.Option(TRAINER["balanced_worlds"],
                                         help="With one-world batches, draw every world equally often instead of "
                                              "by its number of frames (a short real drive among simulated worlds)."),
    validation_protocol: str = typer.Option(TRAINER["validation_protocol"],
                                            help="Across-sessions protocol of the validation recall@1."),
    validation_queries_from: float = typer.Option(
        TRAINER["validation_queries_from"],
        help="A validation sequence of one session (scored with kitti-logg3d) takes its queries from this many "
             "seconds after its first frame on, e.g. the revisits after the part sliced off for training."),
    translation: float = typer.Option(Augmentation.translation,
                                      help="Augmentation: uniform x, y shift up to this (m)."),
    dropout: float = typer.Option(Augmentation.dropout, help="Augmentation: drop up to this fraction of points."),
    flip: float = typer.Option(Augmentation.flip, help="Augmentation: probability of each mirror flip."),
    no_yaw: bool = typer.Option(False, "--no-yaw", help="Augmentation: no random yaw."),
    option: list[str] = typer.Option([], help="Architecture option KEY=VALUE, e.g. dim=128 (repeatable)."),
    preprocess: list[str] = typer.Option([], help="Preprocessing option KEY=VALUE, e.g. points=512 (repeatable)."),
    init: Path = typer.Option(None, help="Start from this checkpoint instead of random weights (with its "
                              "architecture and preprocessing: --option is refused, --preprocess only takes the "
                              "encoder's view options, e.g. fov_deg=70.4 for bspr)."),
    cache: Path = typer.Option(None, help="Folder of prepared clouds, shared between runs (default: OUT/cache)."),
    device: str = typer.Option(TRAINER["device"], help="cpu or cuda (cuda:N)."),
    threads: int = typer.Option(None, help="torch CPU threads (default: torch's)."),
    seed: int = typer.Option(TRAINER["seed"], help="Seed of the batch draws and augmentation."),
    resume: bool = typer.Option(TRAINER["resume"], help="Continue from OUT/train_state.pt when it exists."),
) -> None:
    """Train with metric learning on pose-derived positives and negatives; prints the history as JSON."""
    import torch  # loaded here, not at import, so that `lidarplace --help` stays quick

    from lidarplace.training.loop import train as run_training

    try:
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise EncoderError(f"--device {device}: this torch build sees no CUDA device; use --device cpu")
        if threads is not None:
            torch.set_num_threads(threads)
        config = TrainConfig(
            encoder=encoder, sequences=sequences, validation=validation, out=out, epochs=epochs,
            steps_per_epoch=steps_per_epoch, batch_size=batch_size, learning_rate=learning_rate,
            average_decay=average_decay, loss=loss,
            margin=margin, branch_weight=branch_weight, match_weight=match_weight,
            positive_radius=positive_radius, negative_radius=negative_radius, coarse_weight=coarse_weight,
            coarse_positive_radius=coarse_positive_radius, coarse_negative_radius=coarse_negative_radius,
            ordered_weight=ordered_weight, ordered_gap=ordered_gap, ordered_margin=ordered_margin,
            nearby_negatives=nearby_negatives, one_world_batches=one_world_batches, balanced_worlds=balanced_worlds,
            validation_protocol=validation_protocol, validation_queries_from=validation_queries_from,
            augmentation=Augmentation(yaw=not no_yaw, translation=translation, dropout=dropout, flip=flip),
            network=encoder_options(option), preprocess=encoder_options(preprocess), init=init, cache=cache,
            device=device, seed=seed, resume=resume)
        result = run_training(config, log=lambda line: typer.echo(line, err=True))
    except ValidationError as error:
        problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in error.errors())
        typer.echo(f"error: {problems}", err=True)
        raise typer.Exit(code=2) from None
    except TRAIN_ERRORS as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(code=2) from None
    typer.echo(json.dumps(result))
