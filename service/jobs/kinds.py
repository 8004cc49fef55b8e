"""What each kind of job does, given validated parameters. A kind is (parameter schema, run, database it
writes or None, a check at submission); adding one here is all a new kind (calibrate, train, adapt) needs."""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from pydantic import BaseModel

from lidarplace.evaluation.protocols import get_protocol
from lidarplace.evaluation.report import summary_lines
from lidarplace.evaluation.run import evaluate, headline
from lidarplace.evaluation.scoring import EvaluationError
from lidarplace.index.database import read_manifest
from lidarplace.index.errors import DatabaseNotFoundError
from lidarplace.localisation.place_scans import build_keeping_scans
from lidarplace.models.encoder import DEFAULT_ENCODER, Encoder
from lidarplace.models.learned import BUNDLED
from lidarplace.scans.sequence import open_sequence
from lidarplace.service.encoders import database_encoder, new_encoder, remember
from lidarplace.service.errors import Conflict, Unprocessable
from lidarplace.service.jobs.paths import artifact_names, confined
from lidarplace.service.schemas import AdaptParams, BuildParams, CalibrateParams, EvaluateParams, TrainParams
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
    check: Callable[[BaseModel, Settings], object] | None = None  # refuses at submission what would fail the job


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
    result, kept = build_keeping_scans(sequence, path, encoder, params.place_scans, every=params.every,
                                       batch_size=params.batch_size, session=params.session, progress=progress,
                                       rerank=params.rerank, ray=context.settings.ray_address,
                                       workers=context.settings.ray_workers)
    if created:
        remember(path, encoder.name, params.options, context.settings)
    return {"database": params.database, **asdict(result), "place_scans_kept": kept}


def run_evaluate(params: EvaluateParams, context: Context) -> dict:
    protocol = get_protocol(params.protocol, params.overrides)
    sequences = [open_sequence(confined(path, context.settings.roots)) for path in evaluate_sequences(params)]
    result = evaluate(protocol, sequences, context.artifacts, new_encoder(params.encoder, params.options,
                                                                          context.settings),
                      rerank=params.rerank, candidates=params.candidates, frame_period=params.frame_period,
                      ray=context.settings.ray_address, workers=context.settings.ray_workers, progress=False,
                      encoded=lambda done, total: context.progress(0.95 * done / total,
                                                                   f"encoded {done} of {total} frames"))
    return {"protocol": protocol.name, "summary": summary_lines(result), **headline(result),
            "artifacts": artifact_names(context.artifacts)}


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


def adapt_config(params: AdaptParams, settings: Settings | None = None):
    """The AdaptConfig of the job's `config`; 422 for a field adapt does not have or a bad value."""
    from lidarplace.training.adapt import AdaptConfig, AdaptError

    try:
        return AdaptConfig.model_validate(params.config)
    except AdaptError as error:
        raise Unprocessable(f"config of an adapt job: {error}") from None


# what adapt leaves in its folder only to train: the drives' training parts (copies of their scans) and a cache
ADAPT_SCRATCH = ("train", "cache")


def run_adapt(params: AdaptParams, context: Context) -> dict:
    """`lidarplace adapt` into the job's artifacts: adapt.json, validation.png and the adapted weights
    (adapted/best); the result is adapt's summary, the report's drives and epochs, and the params of a build
    job that uses what adapt chose."""
    from lidarplace.training.adapt import REPORT, adapt

    config = adapt_config(params)
    sequences = [confined(path, context.settings.roots) for path in params.sequences]
    try:
        summary = adapt(sequences, context.artifacts, config, progress=context.progress)
    finally:
        for scratch in ADAPT_SCRATCH:
            shutil.rmtree(context.artifacts / scratch, ignore_errors=True)
    report = json.loads((context.artifacts / REPORT).read_text())
    options = {"checkpoint": f"job:{context.artifacts.name}"} if summary["checkpoint"] else summary["encoder_options"]
    result = {**summary, "build_job": {"encoder": "bspr", "options": options, "rerank": summary["ranking"] != "cosine"},
              "sensor": report["sensor"], "steps_per_epoch": report["steps_per_epoch"], "drives": report["drives"],
              "epochs": report["epochs"],
              "artifacts": artifact_names(context.artifacts)}
    return json.loads(json.dumps(result, default=str))


KINDS: dict[str, Kind] = {
    "build": Kind(BuildParams, run_build, lambda p: [p.sequence], lambda p: p.database, build_encoder),
    "evaluate": Kind(EvaluateParams, run_evaluate, evaluate_sequences, lambda p: None),
    "calibrate": Kind(CalibrateParams, run_calibrate, lambda p: [p.sequence], lambda p: p.database),
    "train": Kind(TrainParams, run_train,
                  lambda p: [*p.sequences, *p.validation, *([p.init] if p.init not in (None, "bundled") else [])],
                  lambda p: None),
    "adapt": Kind(AdaptParams, run_adapt, lambda p: p.sequences, lambda p: None, adapt_config),
}
