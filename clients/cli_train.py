"""`lidarplace train`: train a learned encoder (bspr, logpr) on sequences with poses."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from pydantic import ValidationError

from lidarplace.clients.errors import INPUT_ERRORS
from lidarplace.config import ConfigError, layered, problems
from lidarplace.evaluation.protocols import ProtocolError
from lidarplace.models.encoder import EncoderError
from lidarplace.scans.sequence import SequenceError
from lidarplace.training.config import TrainConfig

TRAIN_ERRORS = (ConfigError, EncoderError, ProtocolError, SequenceError, *INPUT_ERRORS)
FIELDS_HELP = "`lidarplace config show train` lists the fields, their defaults and what they do"


def train(
    encoder: str = typer.Option(None, help="Encoder to train: bspr or logpr."),
    sequences: list[Path] = typer.Option([], help="Training sequence, or `lidarplace simulate` output (repeatable)."),
    out: Path = typer.Option(None, help="Checkpoint folder: last epoch here, best validation recall@1 in OUT/best."),
    validation: list[Path] = typer.Option([], help="Validation sequence or simulate output (repeatable; default: "
                                                   "the training frames)."),
    init: Path = typer.Option(None, help="Start from this checkpoint instead of random weights (with its "
                              "architecture and preprocessing: network options are refused, preprocessing only "
                              "takes the encoder's view options, e.g. --set preprocess.fov_deg=70.4 for bspr)."),
    cache: Path = typer.Option(None, help="Folder of prepared clouds, shared between runs (default: OUT/cache)."),
    config: Path = typer.Option(None, help=f"JSON (or TOML, named .toml) file of training config fields; "
                                           f"{FIELDS_HELP}."),
    assignments: list[str] = typer.Option([], "--set", help="FIELD=VALUE over the defaults, --config and the options "
                                                            "above (repeatable; the value is JSON where it parses), "
                                                            "e.g. epochs=15, learning_rate=1e-4, augmentation.yaw="
                                                            f"false, network.dim=128, preprocess.points=512; "
                                                            f"{FIELDS_HELP}."),
    threads: int = typer.Option(None, help="torch CPU threads (default: torch's)."),
) -> None:
    """Train with metric learning on pose-derived positives and negatives; prints the history as JSON."""
    import torch  # loaded here, not at import, so that `lidarplace --help` stays quick

    from lidarplace.training.loop import train as run_training

    try:
        values = layered(file=config, assignments=assignments, encoder=encoder, sequences=sequences or None,
                         out=out, validation=validation or None, init=init, cache=cache)
        chosen = TrainConfig.model_validate(values)
        if chosen.device.startswith("cuda") and not torch.cuda.is_available():
            raise EncoderError(f"device {chosen.device}: this torch build sees no CUDA device; use --set device=cpu")
        if threads is not None:
            torch.set_num_threads(threads)
        result = run_training(chosen, log=lambda line: typer.echo(line, err=True))
    except ValidationError as error:
        typer.echo(f"error: {problems(error, TrainConfig)}", err=True)
        raise typer.Exit(code=2) from None
    except TRAIN_ERRORS as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(code=2) from None
    typer.echo(json.dumps(result))


ADAPT_FIELDS_HELP = "`lidarplace config show adapt` lists the fields, their defaults and what they do"


def adapt(
    sequences: list[Path] = typer.Option(..., "--sequence", help="A drive with poses and times, in any layout "
                                                                 "`lidarplace scan info` reads (repeatable)."),
    out: Path = typer.Option(..., help="Folder: adapt.json, validation.png, the adapted weights (adapted/best) "
                                       "and their training files."),
    config: Path = typer.Option(None, help=f"JSON (or TOML) file of adapt's fields; {ADAPT_FIELDS_HELP}."),
    assignments: list[str] = typer.Option([], "--set", help=f"FIELD=VALUE over the defaults and --config "
                                                            f"(repeatable); {ADAPT_FIELDS_HELP}."),
    threads: int = typer.Option(None, help="torch CPU threads (default: torch's)."),
) -> None:
    """Fine-tune the bundled bspr weights on your own drive; print which weights to build with, as JSON."""
    import torch

    from lidarplace.training.adapt import AdaptConfig, AdaptError
    from lidarplace.training.adapt import adapt as run_adapt

    try:
        chosen = AdaptConfig.model_validate(layered(file=config, assignments=assignments))
        if threads is not None:
            torch.set_num_threads(threads)
        result = run_adapt(sequences, out, chosen, log=lambda line: typer.echo(line, err=True))
    except (AdaptError, *TRAIN_ERRORS) as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(code=2) from None
    typer.echo(json.dumps(result))
