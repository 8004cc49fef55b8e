"""`lidarplace place-scans`, `calibrate`, `locate`, `loops`: poses and verification from the command line."""

from __future__ import annotations

import json
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import typer
from tqdm import tqdm

from lidarplace.clients.errors import INPUT_ERRORS, UsageError
from lidarplace.clients.options import encoder_options
from lidarplace.models.encoder import DEFAULT_ENCODER

ENCODER_OPTION_HELP = ("How the database's encoder is built again, KEY=VALUE, e.g. checkpoint=FOLDER for one built "
                       "with --option checkpoint=FOLDER (repeatable).")

VERIFY_TOP_HELP = "Of those, how many to register (default: the service's if the database keeps place scans, else 0)"

# Torch, open3d and scikit-learn load only when a command runs, so `lidarplace --help` stays quick.


def _pose_errors() -> tuple[type[Exception], ...]:
    from lidarplace.index.errors import DatabaseError
    from lidarplace.localisation.calibrate import CalibrationError
    from lidarplace.localisation.verify import VerificationError
    from lidarplace.models.encoder import EncoderError
    from lidarplace.models.pose_common import PoseModelError

    return PoseModelError, DatabaseError, EncoderError, CalibrationError, VerificationError, *INPUT_ERRORS


@contextmanager
def _exit_on_bad_input():
    try:
        yield
    except (*_pose_errors(), UsageError) as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(code=2) from None


def _bar(description: str):
    bar = tqdm(desc=description, unit="frame", disable=None)

    def advance(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    return bar, advance


def place_scans(
    db: Path = typer.Option(..., help="Database folder built from --sequence."),
    sequence: Path = typer.Option(..., help="The sequence its places came from."),
    session: str = typer.Option(None, help="Session name of the places (default: the sequence folder's name)."),
    voxel: float = typer.Option(None, help="Voxel size (m) of the stored copies (default 0.25)."),
) -> None:
    """Keep a downsampled copy of each place's scan beside the database, for registration (`build` keeps them unless
    given --no-place-scans; this adds those it lacks)."""
    from lidarplace.localisation.place_scans import DEFAULT_VOXEL, keep_place_scans

    voxel = DEFAULT_VOXEL if voxel is None else voxel
    with _exit_on_bad_input():
        if not voxel > 0:
            raise UsageError(f"--voxel must be positive metres, got {voxel}")
        bar, advance = _bar("place scans")
        with bar:
            written = keep_place_scans(db, sequence, session, voxel, advance)
    typer.echo(json.dumps({"db": str(db), "written": written}))


def calibrate(
    db: Path = typer.Option(..., help="Database folder."),
    sequence: Path = typer.Option(..., help="A query session with ground-truth poses (not one of the database's)."),
    precision: float = typer.Option(0.99, help="Precision the thresholds must reach."),
    every: int = typer.Option(1, min=1, help="Use every K-th frame."),
    k: int = typer.Option(20, min=1, help="Places retrieved per query (hard negatives are found among them)."),
    verify_top: int = typer.Option(3, min=1, help="Candidates registered per query."),
    encoder_option: list[str] = typer.Option([], help=ENCODER_OPTION_HELP),
) -> None:
    """Choose the descriptor-distance and verification thresholds on a sequence and store them in the database."""
    from lidarplace.localisation.calibrate import calibrate_database

    with _exit_on_bad_input():
        if not 0 < precision <= 1:
            raise UsageError(f"--precision must be in (0, 1], got {precision}")
        if verify_top > k:
            raise UsageError(f"--verify-top {verify_top} exceeds -k {k}")
        bar, advance = _bar("calibrate")
        with bar:
            calibration = calibrate_database(db, sequence, precision, every, k, verify_top, progress=advance,
                                             encoder_options=encoder_options(encoder_option))
    typer.echo(json.dumps({"db": str(db), "confidence_threshold": calibration.confidence_threshold,
                           "descriptor_threshold": calibration.descriptor_threshold, **calibration.report}))


def _pose_model_of(database, pose_model: Path | None):
    """The pose model named on the command line (checked against the database's map), else the database's own, else
    None."""
    from lidarplace.localisation.locate import check_pose_model_fits
    from lidarplace.models.pose_models import database_pose_model, load_pose_model

    if pose_model is None:
        return database_pose_model(database.path)
    model = load_pose_model(pose_model)
    check_pose_model_fits(database, model)
    return model


def _check_verify_top(verify_top: int | None, top: int) -> None:
    if verify_top is not None and verify_top > top:
        raise UsageError(f"--verify-top {verify_top} exceeds --top {top}")


def locate_command(
    scan: Path = typer.Argument(..., help="Scan file (.bin, .pcd, .ply, .npy)."),
    db: Path = typer.Option(..., help="Database folder."),
    top: int = typer.Option(5, min=1, help="Places to return."),
    verify_top: int = typer.Option(None, min=0, help=VERIFY_TOP_HELP),
    pose_model: Path = typer.Option(None, help="Pose-model checkpoint folder (default: the database's, if any)."),
    encoder_option: list[str] = typer.Option([], help=ENCODER_OPTION_HELP),
    earlier: list[Path] = typer.Option([], help="An earlier scan of the same drive, for a pose model with a window "
                                                "(repeatable, oldest first; docs/pose.md)."),
    odometry: Path = typer.Option(None, help="With --earlier: KITTI-layout poses of the earlier scans and then the "
                                             "query, one line each, in any one frame (e.g. the robot's odometry)."),
    times: Path = typer.Option(None, help="With --earlier: their times and then the query's, one per line (s, as a "
                                          "KITTI times.txt), checked to be increasing."),
) -> None:
    """Print the service's answer as JSON: the top places, the best pose (pose_estimates.best: verified, else
    map-free, with its probability of being within 2 m and 5 deg), the verified and map-free poses, the timings."""
    from lidarplace.index.database import PlaceDatabase
    from lidarplace.localisation.locate import Localiser, database_encoder
    from lidarplace.scans.io import read_scan
    from lidarplace.scans.poses import read_kitti_poses, read_times
    from lidarplace.service.answers import query_result
    from lidarplace.timing import Stopwatch

    with _exit_on_bad_input():
        _check_verify_top(verify_top, top)
        if (odometry is not None or times is not None) and not earlier:
            raise UsageError("--odometry and --times are of --earlier scans; pass those too")
        watch = Stopwatch()
        with watch.step("decode"):
            points = read_scan(scan).points
            window = [read_scan(path).points for path in earlier]
        poses = read_kitti_poses(odometry) if odometry is not None else None
        stamps = read_times(times) if times is not None else None
        with PlaceDatabase.open(db) as database:
            localiser = Localiser(database, database_encoder(database, encoder_options(encoder_option)),
                                  _pose_model_of(database, pose_model))
            located = localiser.locate(points, top_n=top, verify_top=verify_top, earlier=window, odometry=poses,
                                       times=stamps, stopwatch=watch)
    answer = query_result(db.name, points, located, {**located.timings_ms, "total": watch.total_ms()})
    typer.echo(answer.model_dump_json(indent=2))


def _progress_bars():
    """A `progress(stage, done, total, stats)` for train_pose_model drawing one tqdm bar per stage."""
    bars = {}

    def progress(stage: str, done: int, total: int, stats: dict) -> None:
        if stage not in bars:
            for bar in bars.values():
                bar.close()
            bars[stage] = tqdm(total=total, desc=f"train-pose {stage}", unit="frame" if stage == "prepare" else
                               "step", disable=None)
        bar = bars[stage]
        if done < bar.n:  # the next sequence's preparation
            bar.reset(total)
        bar.total, bar.n = total, done
        shown = {"epoch": stats.get("epoch"), "loss": stats.get("loss")}
        if "position_median_m" in stats:
            shown.update(val_m=stats["position_median_m"], val_deg=stats["orientation_median_deg"])
        bar.set_postfix({k: f"{v:.3f}" if isinstance(v, float) else v for k, v in shown.items() if v is not None},
                        refresh=False)
        bar.refresh()

    return progress, bars


METHODS = ("scene-coordinates", "apr")


POSE_FIELDS_HELP = ("`lidarplace config show train-pose-scr` (or train-pose-apr) lists the fields, their defaults "
                    "and what they do")


def train_pose(
    sequences: list[Path] = typer.Option(..., help="Sequences of one map, with poses (repeatable)."),
    out: Path = typer.Option(..., help="Checkpoint folder: model.safetensors, scr.json or apr.json, validation.png "
                                       "and the train state a rerun resumes from."),
    validation: Path = typer.Option(None, help="A session of the same map, not trained on: picks the best epoch "
                                               "and calibrates the confidence."),
    method: str = typer.Option("scene-coordinates", help="scene-coordinates (default: world coordinates of the "
                                                         "scan's BEV cells, then RANSAC; docs/pose.md) or apr "
                                                         "(APR-BiCA's direct regression)."),
    preset: str = typer.Option("cpu", help="apr only: model sizes, cpu (trains in minutes on 2 cores) or paper "
                                           "(APR-BiCA's)."),
    config: Path = typer.Option(None, help="JSON (or TOML, named .toml) file of training config fields, the model's "
                                           f"under model; {POSE_FIELDS_HELP}."),
    assignments: list[str] = typer.Option([], "--set", help="FIELD=VALUE over the defaults (and the preset) and "
                                                            "--config (repeatable; the value is JSON where it "
                                                            "parses), e.g. epochs=14, max_minutes=50, device=cuda, "
                                                            "contrastive_weight=2 (KP-CL), window_scans=0, "
                                                            f"model.rings=16; {POSE_FIELDS_HELP}."),
    sensor: str = typer.Option(None, help="Sensor profile of the map's scans, model.sensor (default: read from the "
                                          "data)."),
    cache: Path = typer.Option(None, help="Folder of prepared frames (default DATA/cache/scr or DATA/cache/apr)."),
    db: Path = typer.Option(None, help="Also attach the trained model to this database."),
) -> None:
    """Train a map-free pose model on one map: it answers a scan's pose from the scan alone."""
    from lidarplace.config import ConfigError, layered
    from lidarplace.models.pose_models import attach_to_database
    from lidarplace.scans.sensor_inference import infer_sensor
    from lidarplace.scans.sequence import open_sequence

    with _exit_on_bad_input():
        if method not in METHODS:
            raise UsageError(f"--method {method!r}: expected one of {', '.join(METHODS)}")
        try:
            given = layered(file=config, assignments=assignments)  # what the file and --set say, no defaults
        except ConfigError as error:
            raise UsageError(str(error)) from None
        if sensor is None and "sensor" not in given.get("model", {}):
            found = {str(path): infer_sensor(open_sequence(path)) for path in sequences}
            if len(set(found.values())) > 1:
                raise UsageError(f"the map's sequences come from different sensors ({found}); train one model "
                                 "per sensor")
            sensor = next(iter(found.values()))
        if sensor is not None:
            given = layered(given, assignments={"model.sensor": sensor})
        progress, bars = _progress_bars()
        try:
            if method == "apr":
                regressor, training = _train_apr(sequences, out, validation, preset, given, cache, progress)
            else:
                regressor, training = _train_scene_coordinates(sequences, out, validation, given, cache, progress)
        finally:
            for bar in bars.values():
                bar.close()
        attached = None
        if db is not None:
            from lidarplace.index.database import PlaceDatabase
            from lidarplace.localisation.locate import check_pose_model_fits

            with PlaceDatabase.open(db) as database:
                check_pose_model_fits(database, regressor)
            attached = str(attach_to_database(out, db))
    info = {key: value for key, value in regressor.info.items() if key != "history"}
    typer.echo(json.dumps({"out": str(out), "method": method, "attached": attached, "sensor": training.model.sensor,
                           **info}))


def _train_apr(sequences, out, validation, preset, given, cache, progress):
    from lidarplace.config import merge
    from lidarplace.models.apr_config import preset as apr_preset
    from lidarplace.training.apr import TrainingConfig, train_pose_model

    base = TrainingConfig(model=apr_preset(preset)).model_dump()  # the preset's sizes, under the file and --set
    training = TrainingConfig.model_validate(merge(base, given))
    return train_pose_model(sequences, out, training, validation, cache, progress), training


def _train_scene_coordinates(sequences, out, validation, given, cache, progress):
    from lidarplace.models.scene_coordinates import KP_CL_DIM
    from lidarplace.training.scene_coordinates import ScrTrainingConfig, train_scene_coordinates

    model = given.get("model", {})
    if given.get("contrastive_weight") and "contrastive_dim" not in model:  # KP-CL's projection, unless given
        model = {"contrastive_dim": KP_CL_DIM, **model}
    training = ScrTrainingConfig.model_validate({**given, "model": model})
    return train_scene_coordinates(sequences, out, training, validation, cache, progress), training


def loops(
    sequence: Path = typer.Option(..., help="Sequence folder."),
    out: Path = typer.Option(..., help="g2o file of the accepted closures; the CSV goes beside it (.csv)."),
    calibration: Path = typer.Option(..., help="Database folder whose calibration (`lidarplace calibrate`) "
                                              "sets the verification threshold."),
    encoder: str = typer.Option(DEFAULT_ENCODER, help="Encoder for the candidates."),
    exclusion: float = typer.Option(30.0, help="Seconds a candidate must be older than the query."),
    verify_top: int = typer.Option(2, min=1, help="Candidates registered per query."),
    frame_period: float = typer.Option(None, help="Seconds between frames, for sequences without times.txt."),
) -> None:
    """Detect loop closures in a sequence, verify them, write g2o EDGE_SE3:QUAT lines and a CSV."""
    from lidarplace.evaluation.loops import find_loop_closures, write_closures
    from lidarplace.localisation.verify import Calibration
    from lidarplace.models.encoder import get_encoder
    from lidarplace.scans.sequence import open_sequence

    with _exit_on_bad_input():
        chosen = Calibration.load(calibration)
        if not chosen.calibrated:
            raise UsageError(f"{calibration}: has no pose calibration; run `lidarplace calibrate --db {calibration}`")
        frames = open_sequence(sequence)
        if frames.times is not None:
            times = frames.times
        elif frame_period is not None and frame_period > 0:
            times = np.arange(len(frames)) * frame_period
        else:
            raise UsageError(f"{sequence}: has no times.txt; pass --frame-period SECONDS (positive)")
        bar, advance = _bar("loops")
        with bar:
            closures = find_loop_closures(frames, get_encoder(encoder), chosen, times, exclusion,
                                          verify_top=verify_top, progress=advance)
        g2o_path, csv_path = write_closures(closures, times, out)
    typer.echo(json.dumps({"closures": len(closures), "g2o": str(g2o_path), "csv": str(csv_path)}))


def evaluate_pose(
    db: Path = typer.Option(..., help="Database folder (with place scans, for verified poses)."),
    sequence: Path = typer.Option(..., help="Query session with ground-truth poses (not one of the database's)."),
    out: Path = typer.Option(..., help="Report folder: pose_report.json, pose_answers.csv (a row per query and "
                                       "method), pose_errors.png, trajectory.png, reliability.png."),
    every: int = typer.Option(1, min=1, help="Use every K-th frame."),
    top: int = typer.Option(5, min=1, help="Places retrieved per query."),
    verify_top: int = typer.Option(None, min=0, help=VERIFY_TOP_HELP),
    pose_model: Path = typer.Option(None, help="Pose-model checkpoint folder (default: the database's, if any)."),
    encoder_option: list[str] = typer.Option([], help=ENCODER_OPTION_HELP),
) -> None:
    """Protocol `pose`: errors, share right (2 m, 5 deg) and confidence reliability of the verified, APR and best
    poses over a query session."""
    from lidarplace.evaluation.pose import estimates_from_located, evaluate_poses, pose_summary, write_pose_report
    from lidarplace.index.database import PlaceDatabase
    from lidarplace.localisation.locate import Localiser, database_encoder
    from lidarplace.scans.sequence import open_sequence

    with _exit_on_bad_input():
        _check_verify_top(verify_top, top)
        query = open_sequence(sequence)
        if query.poses is None:
            raise UsageError(f"{sequence}: has no poses; the pose protocol needs ground truth")
        frames = list(range(0, len(query), every))
        bar, advance = _bar("evaluate-pose")
        with bar, PlaceDatabase.open(db) as database:
            localiser = Localiser(database, database_encoder(database, encoder_options(encoder_option)),
                                  _pose_model_of(database, pose_model))
            located = localiser.locate_sequence(query, frames, advance, top_n=top, verify_top=verify_top)
        estimates, confidences, top1 = estimates_from_located(located)
        truth = query.poses[frames]
        result = evaluate_poses(truth, estimates, top1, confidences=confidences)
        paths = write_pose_report(out, result, truth, estimates, frames=frames)
    summary = pose_summary(result)
    typer.echo(json.dumps({"queries": result["queries"], "top1_right": result["top1_right"],
                           "methods": summary["methods"], "report": str(paths["pose_report.json"]),
                           "csv": str(paths["pose_answers.csv"])}))


def register(app: typer.Typer) -> None:
    app.command("place-scans")(place_scans)
    app.command()(calibrate)
    app.command("locate")(locate_command)
    app.command("train-pose")(train_pose)
    app.command()(loops)
    app.command("evaluate-pose")(evaluate_pose)
