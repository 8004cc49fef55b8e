"""What each kind of job does, given validated parameters. A kind is (parameter schema, run, database it
writes or None); adding one here is all a new kind (calibrate, train) needs."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel

from lidarplace.evaluation.encoding import encode_sequence
from lidarplace.evaluation.protocols import get_protocol
from lidarplace.evaluation.report import build_manifest, summary_lines, write_report
from lidarplace.evaluation.retrieval import rerank_search
from lidarplace.evaluation.scoring import EvaluationError, evaluate_across_sessions, evaluate_within_sequence
from lidarplace.index.build import build_database
from lidarplace.index.database import read_manifest
from lidarplace.index.errors import DatabaseNotFoundError
from lidarplace.localisation.place_scans import keep_place_scans
from lidarplace.models.encoder import DEFAULT_ENCODER, Encoder
from lidarplace.models.learned import BUNDLED
from lidarplace.scans.sequence import Sequence, open_sequence
from lidarplace.service.encoders import database_encoder, new_encoder, remember
from lidarplace.service.errors import Conflict
from lidarplace.service.jobs.paths import confined
from lidarplace.service.schemas import BuildParams, CalibrateParams, EvaluateParams, TrainParams
from lidarplace.service.settings import Settings

Progress = Callable[[float, str], None]


@dataclass(frozen=True)
class Context:
    settings: Settings
    artifacts: Path
    progress: Progress


@dataclass(frozen=True)
class Kind:
    params: type[BaseModel]
    run: Callable[[BaseModel, Context], dict]
    sequences: Callable[[BaseModel], list[str]]  # the paths to confine
    writes: Callable[[BaseModel], str | None]  # the database it writes, for one writer at a time


def build_encoder(params: BuildParams, settings: Settings) -> Encoder:
    """The encoder a build uses: as asked, else the existing database's, else the default; 409 when the
    database was built by another."""
    path = settings.databases_dir / params.database
    try:
        manifest = read_manifest(path)
    except DatabaseNotFoundError:
        return new_encoder(params.encoder or DEFAULT_ENCODER, params.options, settings)
    if params.encoder is None:
        return database_encoder(path, manifest)
    encoder, built = new_encoder(params.encoder, params.options, settings), manifest["encoder"]
    if built["config_hash"] != encoder.config_hash:
        raise Conflict(f"database {params.database!r} was built by encoder {built['name']!r} (config hash "
                       f"{built['config_hash'][:12]}), not by {encoder.name!r} with these options (config hash "
                       f"{encoder.config_hash[:12]}); leave encoder out to use the database's, or build a new one")
    return encoder


def run_build(params: BuildParams, context: Context) -> dict:
    sequence = confined(params.sequence, context.settings.roots)
    encoder = build_encoder(params, context.settings)

    stored = 0

    def progress(done: int, total: int) -> None:
        nonlocal stored
        stored += done
        context.progress(stored / max(total, 1), f"{stored} of {total} frames stored")

    path = context.settings.databases_dir / params.database
    created = not path.exists()
    result = build_database(sequence, path, encoder, every=params.every, batch_size=params.batch_size,
                            session=params.session, progress=progress, rerank=params.rerank,
                            ray=context.settings.ray_address, workers=context.settings.ray_workers)
    if created:
        remember(path, encoder.name, params.options, context.settings)
    kept = 0
    if params.place_scans:
        kept = keep_place_scans(path, sequence, params.session, progress=lambda done, total: context.progress(
            done / max(total, 1), f"{done} of {total} place scans kept"))
    return {"database": params.database, **asdict(result), "place_scans_kept": kept}


def _times(sequence: Sequence, frame_period: float | None) -> np.ndarray:
    if sequence.times is not None:
        return sequence.times
    if frame_period is None:
        raise EvaluationError(f"{sequence.name}: the sequence has no times.txt; give frame_period (seconds)")
    return np.arange(len(sequence)) * frame_period


def _poses(sequence: Sequence) -> np.ndarray:
    if sequence.poses is None:
        raise EvaluationError(f"{sequence.name}: the sequence has no poses; ground truth needs one per frame")
    return sequence.poses


def run_evaluate(params: EvaluateParams, context: Context) -> dict:
    protocol = get_protocol(params.protocol, params.overrides)
    within = protocol.kind == "within-sequence"
    paths = evaluate_sequences(params)
    if within != (params.sequence is not None):
        raise EvaluationError(f"protocol {protocol.name!r} is {protocol.kind}: give "
                              + ("sequence" if within else "db_sequence and query_sequence"))
    sequences = [open_sequence(confined(path, context.settings.roots)) for path in paths]
    encoder = new_encoder(params.encoder, params.options, context.settings)
    if params.rerank and not encoder.reranks:
        raise EvaluationError(f"encoder {params.encoder!r} has no exact distance of its own; set rerank false")
    total, encoded = sum(len(s) for s in sequences), []
    for sequence in sequences:
        done = sum(len(s) for s in sequences[:len(encoded)])
        encoded.append(encode_sequence(
            encoder, sequence, params.rerank, progress=False, ray=context.settings.ray_address,
            workers=context.settings.ray_workers, encoded=lambda n, done=done: context.progress(
                0.95 * (done + n) / total, f"encoded {done + n} of {total} frames")))
    (query_vectors, query_payloads), (db_vectors, db_payloads) = encoded[-1], encoded[0]
    search = None
    if params.rerank:
        search = rerank_search(query_vectors, db_vectors, params.candidates,
                               lambda row, rows: encoder.rerank(query_payloads[row], db_payloads[rows]).distances)
    if within:
        result = evaluate_within_sequence(db_vectors, _poses(sequences[0]),
                                          _times(sequences[0], params.frame_period), protocol, search)
    else:
        result = evaluate_across_sessions(db_vectors, _poses(sequences[0]), query_vectors, _poses(sequences[1]),
                                          protocol, search)
    data = {"sequences": [{"path": str(s.path), "layout": s.layout, "frames": len(s)} for s in sequences]}
    source = {"encoder": encoder.identity, "rerank": params.rerank,
              "candidates": params.candidates if params.rerank else None}
    written = write_report(context.artifacts, result, build_manifest(protocol, data, source))
    return {"protocol": protocol.name, "summary": summary_lines(result), "warnings": result["warnings"],
            "recall_at_1": result.get("recall_at_1"), "max_f1": result.get("max_f1"),
            "artifacts": sorted(path.name for path in written.values())}


def evaluate_sequences(params: EvaluateParams) -> list[str]:
    if params.sequence is not None:
        if params.db_sequence or params.query_sequence:
            raise EvaluationError("give sequence alone, or db_sequence with query_sequence")
        return [params.sequence]
    if not (params.db_sequence and params.query_sequence):
        raise EvaluationError("give sequence (within one sequence), or db_sequence with query_sequence")
    return [params.db_sequence, params.query_sequence]


def run_calibrate(params: CalibrateParams, context: Context) -> dict:
    from lidarplace.localisation.calibrate import calibrate_database

    calibration = calibrate_database(
        context.settings.databases_dir / params.database, confined(params.sequence, context.settings.roots),
        target_precision=params.target_precision, every=params.every, verify_top=params.verify_top,
        progress=lambda done, total: context.progress(0.95 * done / total, f"located {done} of {total} frames"))
    return {"database": params.database, **json.loads(json.dumps(asdict(calibration), default=str))}


def run_train(params: TrainParams, context: Context) -> dict:
    from lidarplace.training.loop import TrainConfig, train

    roots = context.settings.roots
    init = None if params.init is None else (
        BUNDLED / params.encoder if params.init == "bundled" else confined(params.init, roots, "init"))
    config = TrainConfig(
        **params.model_dump(exclude={"sequences", "validation", "init"}, exclude_none=True),
        out=context.artifacts / "checkpoint", init=init,
        sequences=[confined(path, roots) for path in params.sequences],
        validation=[confined(path, roots) for path in params.validation], progress=False)

    def log(line: str) -> None:
        epoch = re.match(r"epoch (\d+):", line)
        context.progress(0.0 if epoch is None else int(epoch.group(1)) / config.epochs, line[-200:])

    return json.loads(json.dumps(train(config, log=log), default=str))


KINDS: dict[str, Kind] = {
    "build": Kind(BuildParams, run_build, lambda p: [p.sequence], lambda p: p.database),
    "evaluate": Kind(EvaluateParams, run_evaluate, evaluate_sequences, lambda p: None),
    "calibrate": Kind(CalibrateParams, run_calibrate, lambda p: [p.sequence], lambda p: p.database),
    "train": Kind(TrainParams, run_train,
                  lambda p: [*p.sequences, *p.validation, *([p.init] if p.init not in (None, "bundled") else [])],
                  lambda p: None),
}
