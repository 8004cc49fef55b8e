"""`lidarplace build`: a place database from a recorded sequence."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from tqdm import tqdm

from lidarplace.clients.errors import INPUT_ERRORS, UsageError
from lidarplace.clients.options import echo_warning, encoder_for_sensor, encoder_options
from lidarplace.index.errors import DatabaseError
from lidarplace.localisation.place_scans import build_keeping_scans
from lidarplace.models.encoder import DEFAULT_ENCODER, EncoderError

BUILD_ERRORS = (DatabaseError, EncoderError, UsageError, *INPUT_ERRORS)


def build(
    sequence: Path = typer.Option(..., help="Sequence folder (KITTI, FAST-LIO keyframes, scans + poses.csv) or bag."),
    db: Path = typer.Option(..., help="Database folder; created when missing, continued when it exists."),
    encoder: str = typer.Option(DEFAULT_ENCODER, help="Encoder name (scancontext, bspr, logpr)."),
    every: int = typer.Option(1, min=1, help="Keep every K-th frame."),
    batch_size: int = typer.Option(32, min=1, help="Frames encoded and committed together."),
    session: str = typer.Option(None, help="Session name of the places (default: the sequence folder's name)."),
    option: list[str] = typer.Option([], help="Encoder option KEY=VALUE, e.g. mounting_height=1.73 (repeatable)."),
    sensor: str = typer.Option(None, help="Sensor profile of the scans (lidarplace scan info names it): one that "
                               "sees less than 360 degrees (livox-avia) sets the encoder's fov_deg."),
    rerank: bool = typer.Option(True, help="A new database ranks queries by the encoder's own exact distance "
                                "where it has one (bspr's match maps, ScanContext's column shifts); --no-rerank "
                                "ranks by the descriptors' cosine alone (better for a bspr fine-tuned on a "
                                "narrow-field drive: docs/encoders.md)."),
    place_scans: bool = typer.Option(True, help="Keep a downsampled copy of each place's scan beside the database "
                                     "(about 90 KB a KITTI HDL-64 scan: docs/database.md), so that a query registers "
                                     "onto its places for a verified pose; --no-place-scans keeps none."),
    index: str = typer.Option("faiss", help="Where a new database keeps its vectors: faiss (in the database's "
                                            "folder, the default) or milvus (a collection at --milvus-uri)."),
    milvus_uri: str = typer.Option(None, help="With --index milvus: a Milvus server (http://HOST:19530) or a "
                                              "milvus-lite file (*.db; docs/scale.md)."),
    ray: str = typer.Option(None, help="Encode on a Ray cluster: 'local' (start one here), 'auto' or HOST:PORT "
                                       "of a running head (docs/scale.md)."),
    ray_workers: int = typer.Option(None, min=1, help="With --ray: encoders, one CPU each (default: the "
                                                      "cluster's CPUs)."),
) -> None:
    """Encode a sequence into a place database, in batches; a rerun continues where the last one stopped."""
    try:
        if index not in ("faiss", "milvus"):
            raise UsageError(f"--index {index!r}: expected faiss or milvus")
        if (index == "milvus") != (milvus_uri is not None):
            raise UsageError("--index milvus needs --milvus-uri URI, and --milvus-uri goes with --index milvus")
        if ray_workers is not None and ray is None:
            raise UsageError("--ray-workers sets the workers of --ray; pass --ray local, auto or HOST:PORT too")
        chosen = encoder_for_sensor(encoder, encoder_options(option), sensor, echo_warning)
        with tqdm(desc="build", unit="frame", disable=None) as bar:

            def advance(frames: int, total: int) -> None:
                bar.total = total
                bar.update(frames)

            result, kept = build_keeping_scans(sequence, db, chosen, place_scans, every=every, batch_size=batch_size,
                                               session=session, progress=advance, rerank=rerank, ray=ray,
                                               workers=ray_workers, milvus_uri=milvus_uri)
    except BUILD_ERRORS as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(code=2) from None
    typer.echo(json.dumps({"db": str(db), "encoder": chosen.name, "config_hash": chosen.config_hash,
                           **vars(result), "place_scans_kept": kept}))
