"""`lidarplace groundtruth` and `lidarplace evaluate`: benchmark protocols on recorded sequences."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

import numpy as np
import typer

from lidarplace.clients.errors import INPUT_ERRORS, UsageError
from lidarplace.clients.options import echo_warning, encoder_for_sensor, encoder_options
from lidarplace.evaluation.groundtruth import (
    GroundTruthError,
    across_sessions_truth,
    save_groundtruth,
    within_sequence_truth,
)
from lidarplace.evaluation.protocols import PRESETS, Protocol, ProtocolError, get_protocol, parse_overrides
from lidarplace.evaluation.report import summary_lines
from lidarplace.evaluation.retrieval import RetrievalError
from lidarplace.evaluation.run import evaluate as run_evaluation
from lidarplace.evaluation.run import sequence_poses
from lidarplace.evaluation.scoring import EvaluationError
from lidarplace.index.cluster import ClusterError
from lidarplace.index.database import RERANK_CANDIDATES
from lidarplace.models.encoder import DEFAULT_ENCODER, EncoderError
from lidarplace.scans.poses import read_kitti_poses, read_times
from lidarplace.scans.sequence import SequenceError, open_sequence

EVALUATION_ERRORS = (ProtocolError, GroundTruthError, EvaluationError, RetrievalError, EncoderError,
                     SequenceError, ClusterError, *INPUT_ERRORS)

PROTOCOL_HELP = f"Protocol preset: {', '.join(PRESETS)}."
SET_HELP = "Override a protocol field, e.g. --set positive_radius=5 (repeatable)."
PERIOD_HELP = "Seconds between frames, for sequences without times.txt (KITTI: 0.10363)."


@contextmanager
def _exit_on_bad_input():
    try:
        yield
    except (*EVALUATION_ERRORS, UsageError) as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(code=2) from None


def _times(times: np.ndarray | None, frames: int, frame_period: float | None, source: Path) -> np.ndarray:
    if times is not None:
        return times
    if frame_period is None:
        raise UsageError(f"{source}: no times; pass --frame-period SECONDS (or --times FILE with --poses)")
    if not frame_period > 0:
        raise UsageError(f"--frame-period must be positive seconds, got {frame_period}")
    return np.arange(frames) * frame_period


def _pose_track(sequence: Path | None, poses_file: Path | None, times_file: Path | None,
                prefix: str) -> tuple[Path, np.ndarray, np.ndarray | None]:
    """(folder, poses, times or None) from a sequence folder or from pose (and time) files."""
    if (sequence is None) == (poses_file is None):
        raise UsageError(f"give --{prefix}sequence DIR or --{prefix}poses FILE, one of them")
    if times_file is not None and poses_file is None:
        raise UsageError("--times goes with --poses; a sequence folder brings its own times.txt")
    if sequence is not None:
        opened = open_sequence(sequence)
        return sequence, sequence_poses(opened), opened.times
    return poses_file.parent, read_kitti_poses(poses_file), read_times(times_file) if times_file else None


def _kind_check(protocol: Protocol, within: bool) -> None:
    if within and protocol.kind != "within-sequence":
        raise UsageError(f"protocol {protocol.name!r} is {protocol.kind}: it needs a database session as well "
                         "as the queries (--db-sequence / --db-poses, or two or more --session)")
    if not within and protocol.kind != "across-sessions":
        raise UsageError(f"protocol {protocol.name!r} is {protocol.kind}: give one sequence, no database session")


def groundtruth(
    sequence: Path = typer.Option(None, help="Sequence folder (the queries)."),
    poses: Path = typer.Option(None, help="Instead of --sequence: a pose file, 12 values a line (KITTI)."),
    times: Path = typer.Option(None, help="With --poses: a time file, one time a line."),
    db_sequence: Path = typer.Option(None, help="Database sequence, for across-sessions protocols."),
    db_poses: Path = typer.Option(None, help="Instead of --db-sequence: the database's pose file."),
    protocol: str = typer.Option(..., help=PROTOCOL_HELP),
    out: Path = typer.Option(None, help="Folder for the file (default: the queries' folder)."),
    set_: list[str] = typer.Option([], "--set", help=SET_HELP),
    frame_period: float = typer.Option(None, help=PERIOD_HELP),
) -> None:
    """Write revisit flags and positive sets from poses, in a file named by the protocol's parameters."""
    with _exit_on_bad_input():
        chosen = get_protocol(protocol, parse_overrides(set_))
        across = db_sequence is not None or db_poses is not None
        _kind_check(chosen, not across)
        folder, query_poses, query_times = _pose_track(sequence, poses, times, "")
        if across:
            truth = across_sessions_truth(query_poses, _pose_track(db_sequence, db_poses, None, "db-")[1], chosen)
        else:
            query_times = _times(query_times, len(query_poses), frame_period, folder)
            truth = within_sequence_truth(query_poses, query_times, chosen)
        path = save_groundtruth(out if out is not None else folder, truth, chosen)
    typer.echo(f"{chosen.describe()}\n{int(truth.is_query.sum())} queries among {len(truth.is_query)} frames, "
               f"{int((truth.is_query & truth.has_positive).sum())} with a positive\nwrote {path}")
    for warning in truth.warnings:
        typer.echo(f"warning: {warning['message']}")


def evaluate(
    sequence: Path = typer.Option(None, help="One sequence: loop closure within it (kitti-logg3d, ...)."),
    db_sequence: Path = typer.Option(None, help="Database session, scored against --query-sequence."),
    query_sequence: Path = typer.Option(None, help="Query session, scored against --db-sequence."),
    session: list[Path] = typer.Option([], help="A session (repeatable): every ordered pair is scored."),
    protocol: str = typer.Option(..., help=PROTOCOL_HELP),
    out: Path = typer.Option(..., help="Report folder: report.json, queries.csv, pr_curve.png, recall_at_n.png."),
    encoder: str = typer.Option(None, help="Encode every frame with this encoder (e.g. scancontext; default "
                                f"{DEFAULT_ENCODER} unless descriptor files are given)."),
    encoder_option: list[str] = typer.Option([], help="Encoder config field, KEY=VALUE (repeatable)."),
    sensor: str = typer.Option(None, help="With --encoder: the scans' sensor profile; one that sees less than "
                               "360 degrees (livox-avia) sets the encoder's fov_deg."),
    rerank: bool = typer.Option(None, help="Rank by the encoder's own exact distance (ScanContext's column-shift "
                                           "distance, bspr's match maps) over cosine candidates, or by cosine alone; "
                                           "default: as a database built with the defaults ranks (re-ranked where "
                                           "the encoder can)."),
    candidates: int = typer.Option(RERANK_CANDIDATES, min=1, help="Cosine candidates re-ranked."),
    descriptors: Path = typer.Option(None, help="Descriptors of --sequence: .npy, one row per frame."),
    db_descriptors: Path = typer.Option(None, help="Descriptors of --db-sequence (.npy)."),
    query_descriptors: Path = typer.Option(None, help="Descriptors of --query-sequence (.npy)."),
    session_descriptors: list[Path] = typer.Option([], help="Descriptors of each --session, in order."),
    set_: list[str] = typer.Option([], "--set", help=SET_HELP),
    frame_period: float = typer.Option(None, help=PERIOD_HELP),
    ray: str = typer.Option(None, help="With --encoder: encode on a Ray cluster: 'local', 'auto' or HOST:PORT "
                                       "(docs/scale.md)."),
    ray_workers: int = typer.Option(None, min=1, help="With --ray: encoders, one CPU each (default: the "
                                                      "cluster's CPUs)."),
) -> None:
    """Score descriptors (from an encoder or from .npy files) with a benchmark protocol and write a report."""
    with _exit_on_bad_input():
        chosen = get_protocol(protocol, parse_overrides(set_))
        paths, files = _sessions(sequence, db_sequence, query_sequence, session, descriptors, db_descriptors,
                                 query_descriptors, session_descriptors)
        _kind_check(chosen, sequence is not None)
        if encoder is not None and files is not None:
            raise UsageError("give either --encoder NAME or descriptor files (--descriptors, --db-descriptors "
                             "with --query-descriptors, or --session-descriptors), not both")
        if encoder is None and files is None:
            encoder = DEFAULT_ENCODER
        if rerank and encoder is None:
            raise UsageError("--rerank needs --encoder: descriptor files carry no payloads to re-rank")
        if (ray is not None or ray_workers is not None) and encoder is None:
            raise UsageError("--ray encodes with --encoder; descriptor files need no encoding")
        if ray_workers is not None and ray is None:
            raise UsageError("--ray-workers sets the workers of --ray; pass --ray local, auto or HOST:PORT too")
        sequences = [open_sequence(path) for path in paths]
        if len({s.name for s in sequences}) != len(sequences):
            raise UsageError(f"sessions need distinct folder names, got {[s.name for s in sequences]}")
        model = encoder_for_sensor(encoder, encoder_options(encoder_option), sensor,
                                   echo_warning) if encoder else None
        result = run_evaluation(chosen, sequences, out, model, files, rerank, candidates, all_pairs=bool(session),
                                frame_period=frame_period, save_descriptors=True, ray=ray, workers=ray_workers)
    typer.echo(chosen.describe())
    for line in summary_lines(result):
        typer.echo(line)
    typer.echo(f"wrote {out}")


def _sessions(sequence, db_sequence, query_sequence, session, descriptors, db_descriptors, query_descriptors,
              session_descriptors) -> tuple[list[Path], list[Path] | None]:
    """The sequence folders of the one chosen form, and their descriptor files (None: encode them)."""
    forms = [sequence is not None, db_sequence is not None or query_sequence is not None, bool(session)]
    if sum(forms) != 1:
        raise UsageError("give exactly one of --sequence, --db-sequence with --query-sequence, or two or "
                         "more --session")
    if sequence is not None:
        if db_descriptors or query_descriptors or session_descriptors:
            raise UsageError("--sequence takes --descriptors, not --db-/--query-/--session-descriptors")
        return [sequence], [descriptors] if descriptors else None
    if descriptors is not None:
        raise UsageError("--descriptors goes with --sequence; across sessions use --db-descriptors and "
                         "--query-descriptors, or --session-descriptors")
    if forms[1]:
        if db_sequence is None or query_sequence is None:
            raise UsageError("--db-sequence and --query-sequence go together")
        if session_descriptors or (db_descriptors is None) != (query_descriptors is None):
            raise UsageError("give both --db-descriptors and --query-descriptors, or neither")
        return [db_sequence, query_sequence], [db_descriptors, query_descriptors] if db_descriptors else None
    if len(session) < 2:
        raise UsageError(f"give two or more --session folders, got {len(session)}")
    if db_descriptors or query_descriptors:
        raise UsageError("--session takes --session-descriptors, one per --session")
    if session_descriptors and len(session_descriptors) != len(session):
        raise UsageError(f"{len(session_descriptors)} --session-descriptors for {len(session)} --session; "
                         "expected one each")
    return list(session), list(session_descriptors) or None


def register(app: typer.Typer) -> None:
    app.command()(groundtruth)
    app.command()(evaluate)
