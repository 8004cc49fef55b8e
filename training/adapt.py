"""`lidarplace adapt`: the bundled bspr weights fine-tuned on a user's own drive, kept only where they beat the
bundled ones on a part of the drive that training never saw.

From drives with poses and times (any layout `open_sequence` reads): the sensor is read from the data and a
narrow field of view becomes bspr's `fov_deg`; the loss radii follow the scene's size; each drive is cut in time
so that its latest revisit queries (`check_share` of them, at least `min_check_revisits`) form the check part,
the frames before the cut the training part. Training starts from the bundled weights, pulled back toward them
(`anchor_weight`, L2-SP), with fewer steps where the training part has few revisits, and stops early once the
check part's score stops rising. The check scores each weights-and-ranking pair (cosine, or bspr's match maps
as a re-ranking database ranks) under kitti-logg3d without its ignore band, so that a wrong match counts.

Refused: a drive without the revisits the check needs, and one whose poses disagree with its scans where it
revisits a place (registration of revisit pairs), as LiDAR odometry without loop closure drifts.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
from pydantic import Field

from lidarplace.config import Config
from lidarplace.evaluation.encoding import encoder_search
from lidarplace.evaluation.groundtruth import GroundTruth, within_sequence_truth
from lidarplace.evaluation.protocols import get_protocol
from lidarplace.evaluation.scoring import evaluate_within_sequence
from lidarplace.index.database import RERANK_CANDIDATES
from lidarplace.localisation.place_scans import downsample
from lidarplace.localisation.verify import RegistrationConfig, register
from lidarplace.models.encoder import get_encoder
from lidarplace.models.learned import BUNDLED, LearnedEncoder
from lidarplace.scans.sensor_inference import infer_sensor
from lidarplace.scans.sensors import get_sensor
from lidarplace.scans.sequence import Sequence, open_sequence, slice_sequence
from lidarplace.training.config import TrainConfig
from lidarplace.training.data import load_frames
from lidarplace.training.loop import encode_frames, train

REPORT, CURVE = "adapt.json", "validation.png"
RANKINGS = ("cosine", "match-map")


class AdaptError(ValueError):
    """A drive that adapt cannot use; the message says what it has and what is needed."""


class AdaptConfig(Config):
    """How `lidarplace adapt` fine-tunes (`lidarplace config show adapt`)."""

    error: ClassVar[type[Exception]] = AdaptError

    time_exclusions: tuple[float, ...] = Field((30.0, 20.0, 15.0, 10.0), min_length=1, description=(
        "seconds by which a revisit's place must be older, tried in order (kitti-logg3d's 30 s first) until the "
        "drive has the revisits the check needs: a short drive may revisit only within 30 s"))
    check_share: float = Field(0.4, gt=0, lt=1, description="share of each drive's revisit queries, the latest, "
                                                            "held out as the check part")
    min_check_revisits: int = Field(8, ge=1, description="revisit queries the check part needs at least")
    min_train_revisits: int = Field(1, ge=0, description="revisit queries the training part needs at least")
    epochs: int = Field(10, ge=1, description="epochs at most")
    patience: int = Field(2, ge=0, description="stop after this many epochs without a better check score")
    steps_per_revisit: float = Field(4.0, gt=0, description="steps an epoch for each revisit query of the "
                                                            "training part, within min_steps and max_steps")
    min_steps: int = Field(10, ge=1, description="steps an epoch at least")
    max_steps: int = Field(40, ge=1, description="steps an epoch at most")
    batch_size: int = Field(16, ge=4, description="frames a step")
    learning_rate: float = Field(1e-4, gt=0, description="AdamW learning rate")
    anchor_weight: float = Field(1e-3, ge=0, description="weight of the squared distance from the bundled weights")
    max_drift_m: float = Field(1.0, gt=0, description="median metres by which registration may move a revisit "
                                                      "pair away from what the poses say")
    drift_pairs: int = Field(20, ge=1, description="revisit pairs registered to check the poses")
    min_f1_gain: float = Field(0.05, ge=0, description="max-F1 gain on the check part that counts as better "
                                                        "without a recall@1 gain of a revisit or more")
    seed: int = Field(0, description="seed of the batch draws")


@dataclass(frozen=True)
class Drive:
    """One drive and where it is cut: training before `cut_s` (seconds after its first frame), checking after."""

    sequence: Sequence
    cut_s: float
    exclusion_s: float  # seconds by which a revisit's place is older
    truth: GroundTruth  # revisits at that exclusion
    train_revisits: int
    check_revisits: int


def check_protocol(queries_from: float = 0.0, time_exclusion: float = 30.0):
    """kitti-logg3d without its ignore band: a predicted match 3 m or more off is a false positive."""
    return get_protocol("kitti-logg3d", {"ignore_radius": None, "queries_from": queries_from,
                                         "time_exclusion": time_exclusion})


def cut_drive(sequence: Sequence, config: AdaptConfig) -> Drive:
    """Where the drive's latest revisit queries begin, at the first of `time_exclusions` that gives the check
    enough of them; refused where none does."""
    if sequence.poses is None or sequence.times is None:
        raise AdaptError(f"{sequence.path}: adapt needs a pose and a time for every frame (poses.txt and times.txt, "
                         "or the layout's own)")
    counts = {}
    for exclusion in config.time_exclusions:
        truth = within_sequence_truth(sequence.poses, sequence.times, check_protocol(0.0, exclusion))
        revisit_times = np.sort(sequence.times[truth.is_query & truth.has_positive] - sequence.times[0])
        count = counts[exclusion] = len(revisit_times)
        check = max(config.min_check_revisits, math.ceil(config.check_share * count))
        if count - check >= config.min_train_revisits:
            return Drive(sequence, float(revisit_times[count - check]), exclusion, truth, count - check, check)
    found = ", ".join(f"{count} at {exclusion:g} s" for exclusion, count in counts.items())
    needed = config.min_check_revisits + config.min_train_revisits
    raise AdaptError(f"{sequence.path}: too few revisit queries (frames within 3 m of one older by the time "
                     f"exclusion): {found}; adapt needs at least {needed}: {config.min_check_revisits} to check the "
                     "adapted weights on, the rest to train on")


def scene_radii(positions: np.ndarray) -> dict:
    """Loss radii for the scene's size: negatives beyond a quarter of its extent (at most bspr's 20 m), coarse
    losses only where the scene is larger than their 50 m negatives twice over."""
    extent = float(np.linalg.norm(positions[:, :2].max(axis=0) - positions[:, :2].min(axis=0)))
    negative = float(np.clip(extent / 4, 5.0, 20.0))
    return {"positive_radius": 3.0, "negative_radius": negative,
            "coarse_weight": 1.0 if extent > 100.0 else 0.0, "extent_m": extent}


def pose_drift(drive: Drive, config: AdaptConfig, extent_m: float) -> dict:
    """Registration of revisit pairs (each query and its nearest older positive) against what the poses say:
    the median metres between the two relative positions, over the pairs that register well."""
    sequence, truth = drive.sequence, drive.truth
    queries = np.flatnonzero(truth.is_query & truth.has_positive)
    chosen = queries[np.linspace(0, len(queries) - 1, min(config.drift_pairs, len(queries))).astype(int)]
    registration = RegistrationConfig(voxel_sizes=(0.4, 0.2, 0.1)) if extent_m < 50 else RegistrationConfig()
    voxel = 0.1 if extent_m < 50 else 0.25
    offsets = []
    for query in chosen:
        positions = sequence.poses[truth.positives[query], :3, 3]
        place = int(truth.positives[query][np.argmin(np.linalg.norm(positions - sequence.poses[query, :3, 3],
                                                                    axis=1))])
        by_poses = np.linalg.inv(sequence.poses[place]) @ sequence.poses[query]
        yaw = float(np.arctan2(by_poses[1, 0], by_poses[0, 0]))
        found = register(downsample(sequence.read(query).xyz, voxel), downsample(sequence.read(place).xyz, voxel),
                         yaw, registration)
        if found.fitness >= 0.5:
            offsets.append(float(np.linalg.norm(found.place_T_query[:3, 3] - by_poses[:3, 3])))
    return {"pairs": len(chosen), "registered": len(offsets),
            "median_m": float(np.median(offsets)) if offsets else None}


def _scores(encoder: LearnedEncoder, frames, drives: list[Drive]) -> dict:
    """Check-part recall@1 and max-F1 of each ranking, the drives' figures weighted by their check revisits, and
    the `score` of the better ranking (what early stopping follows)."""
    vectors, payloads = encode_frames(encoder, frames.clouds)
    figures = {ranking: {"recall_at_1": 0.0, "max_f1": 0.0} for ranking in RANKINGS}
    total = sum(drive.check_revisits for drive in drives)
    start = 0
    for drive in drives:
        rows = slice(start, start + len(drive.sequence))
        start = rows.stop
        protocol = check_protocol(drive.cut_s, drive.exclusion_s)
        for ranking in RANKINGS:
            search = None if ranking == "cosine" else encoder_search(
                encoder, (vectors[rows], payloads[rows]), (vectors[rows], payloads[rows]), RERANK_CANDIDATES)
            result = evaluate_within_sequence(vectors[rows], drive.sequence.poses, drive.sequence.times, protocol,
                                              search)
            weight = drive.check_revisits / total
            figures[ranking]["recall_at_1"] += weight * (result["recall_at_1"] or 0.0)
            figures[ranking]["max_f1"] += weight * (result["max_f1"] or 0.0)
    return {**figures, "score": max(_score(figures[ranking]) for ranking in RANKINGS)}


def _score(figures: dict) -> float:
    return (figures["recall_at_1"] + figures["max_f1"]) / 2


def _options(scores: dict, weights: str, view: dict) -> list[dict]:
    """The weights' rankings as choices, the default (match maps, as a database built with the defaults ranks)
    first."""
    return [{"weights": weights, "view": view, "ranking": ranking, **scores[ranking]}
            for ranking in ("match-map", "cosine")]


def _choose(options: list[dict], check_revisits: int, min_f1_gain: float) -> dict:
    """The first option (the default), unless others beat it by more than noise: then the best of those."""
    better = [option for option in options[1:] if _beats(option, options[0], check_revisits, min_f1_gain)]
    return max(better, key=_score) if better else options[0]


def _beats(option: dict, baseline: dict, check_revisits: int, min_f1_gain: float) -> bool:
    """No lower in recall@1 and max-F1, and better by more than noise: at least one more check revisit found
    first, or max-F1 up by `min_f1_gain`."""
    recall_gain = option["recall_at_1"] - baseline["recall_at_1"]
    f1_gain = option["max_f1"] - baseline["max_f1"]
    if recall_gain < -1e-9 or f1_gain < -1e-9:
        return False
    return recall_gain >= 1 / check_revisits - 1e-9 or f1_gain >= min_f1_gain - 1e-9


def adapt(sequences: list[Path], out: Path, config: AdaptConfig = AdaptConfig(),
          progress: Callable[[float, str], None] | None = None, log: Callable[[str], None] = print) -> dict:
    """Fine-tune bspr on the drives and write `out`: the adapted weights (`out/adapted/best`), `adapt.json` and the
    check curve; returns the summary `lidarplace adapt` prints."""
    out = Path(out)
    say = progress or (lambda fraction, note: None)
    drives_seen = [open_sequence(path) for path in sequences]
    sensors = {str(s.path): infer_sensor(s) for s in drives_seen}
    if len(set(sensors.values())) > 1:
        raise AdaptError(f"the drives come from different sensors ({sensors}); adapt one sensor's drives at a time")
    sensor = next(iter(sensors.values()))
    fov = get_sensor(sensor).horizontal_fov_deg
    view = {"fov_deg": fov} if fov < 360 else {}
    drives = [cut_drive(sequence, config) for sequence in drives_seen]
    radii = scene_radii(np.concatenate([d.sequence.poses[:, :3, 3] for d in drives]))
    say(0.02, "checking the poses against the scans at revisits")
    drift = {str(d.sequence.path): pose_drift(d, config, radii["extent_m"]) for d in drives}
    for path, found in drift.items():
        if found["median_m"] is not None and found["median_m"] > config.max_drift_m:
            raise AdaptError(f"{path}: where the drive revisits a place, registration moves the scans a median "
                             f"{found['median_m']:.2f} m from where the poses put them ({found['registered']} pairs); "
                             f"expected under {config.max_drift_m:g} m: the poses drift (odometry without loop "
                             "closure?); adapt a drive with loop-closed poses")
    training_parts = []
    for drive in drives:
        part = out / "train" / drive.sequence.name
        shutil.rmtree(part, ignore_errors=True)  # of an earlier run, whose cut may differ
        slice_sequence(drive.sequence, part, until=drive.cut_s)
        training_parts.append(part)
    train_revisits = sum(d.train_revisits for d in drives)
    steps = int(np.clip(round(config.steps_per_revisit * train_revisits), config.min_steps, config.max_steps))
    cache = out / "cache"
    say(0.05, "scoring the bundled weights on the check part")
    check_revisits = sum(d.check_revisits for d in drives)
    # across a narrow view first (the sensor's own), then all around, as the bundled weights were trained
    frames_of, options, curves = {}, [], {}
    for each in ([view, {}] if view else [view]):
        encoder = get_encoder("bspr", **each)
        frames_of[bool(each)] = load_frames([d.sequence.path for d in drives], encoder, cache, progress=False)
        curves[bool(each)] = _scores(encoder, frames_of[bool(each)], drives)
        options += _options(curves[bool(each)], "bundled", each)
    bundled = _choose(options, check_revisits, config.min_f1_gain)
    train_view = bundled["view"]  # fine-tune from the better start
    frames = frames_of[bool(train_view)]
    log(f"bundled weights on the check part: recall@1 {bundled['recall_at_1']:.3f}, max-F1 {bundled['max_f1']:.3f} "
        f"({_described(bundled, view)})")
    history: list[dict] = []

    def validate(encoder: LearnedEncoder) -> dict:
        scores = _scores(encoder, frames, drives)
        history.append(scores)
        say(0.05 + 0.9 * len(history) / config.epochs, f"epoch {len(history)}: check score {scores['score']:.3f}")
        best = max(RANKINGS, key=lambda ranking: _score(scores[ranking]))
        return {**scores[best], "score": scores["score"]}

    adapted_folder = out / "adapted"
    training = TrainConfig(
        encoder="bspr", init=BUNDLED / "bspr", preprocess=train_view, sequences=training_parts, out=adapted_folder,
        epochs=config.epochs, patience=config.patience, steps_per_epoch=steps, batch_size=config.batch_size,
        learning_rate=config.learning_rate, anchor_weight=config.anchor_weight, branch_weight=1.0,
        positive_radius=radii["positive_radius"], negative_radius=radii["negative_radius"],
        coarse_weight=radii["coarse_weight"], seed=config.seed, cache=cache, resume=False, progress=False)
    train(training, log=log, validate=validate)
    best_epoch = max(reversed(history), key=lambda scores: scores["score"])  # the latest of ties, as train saves
    adapted = _choose(_options(best_epoch, str(adapted_folder / "best"), train_view), check_revisits,
                      config.min_f1_gain)
    adapted_wins = _beats(adapted, bundled, check_revisits, config.min_f1_gain)
    reasons = _reasons(drives, radii, view, train_view, steps, bundled, adapted, adapted_wins)
    chosen = adapted if adapted_wins else bundled
    summary = {
        "checkpoint": chosen["weights"] if adapted_wins else None,
        "adapted_weights": str(adapted_folder / "best"),
        "ranking": chosen["ranking"],
        "encoder_options": {"checkpoint": chosen["weights"]} if adapted_wins else chosen["view"],
        "build": _build_hint(chosen["weights"] if adapted_wins else None, chosen["ranking"],
                             {} if adapted_wins else chosen["view"]),
        "check_revisits": check_revisits,
        "bundled": {key: round(bundled[key], 4) for key in ("recall_at_1", "max_f1")},
        "adapted": {key: round(adapted[key], 4) for key in ("recall_at_1", "max_f1")},
        "reasons": reasons, "report": str(out / REPORT)}
    report = {**summary, "sensor": sensor, "view": view, "train_view": train_view, "radii": radii,
              "steps_per_epoch": steps,
              "drives": [{"path": str(d.sequence.path), "frames": len(d.sequence), "cut_s": d.cut_s,
                          "time_exclusion_s": d.exclusion_s,
                          "train_revisits": d.train_revisits, "check_revisits": d.check_revisits,
                          "pose_drift": drift[str(d.sequence.path)]} for d in drives],
              "choices": options, "epochs": history, "config": config.model_dump()}
    (out / REPORT).write_text(json.dumps(report, indent=2) + "\n")
    _plot(history, curves[bool(train_view)], out / CURVE)
    say(1.0, "adapted weights kept" if adapted_wins else "bundled weights kept")
    return summary


def _reasons(drives: list[Drive], radii: dict, view: dict, train_view: dict, steps: int, bundled: dict, best: dict,
             adapted_wins: bool) -> list[str]:
    check = sum(d.check_revisits for d in drives)
    train_revisits = sum(d.train_revisits for d in drives)
    reasons = [f"scene {radii['extent_m']:.0f} m across: negatives beyond {radii['negative_radius']:.1f} m"
               + ("" if radii["coarse_weight"] else ", no coarse losses"),
               f"{train_revisits} revisit queries to train on: {steps} steps an epoch",
               f"{check} revisit queries after the cut to check on"]
    exclusions = sorted({d.exclusion_s for d in drives})
    if exclusions != [30.0]:
        reasons.append(f"revisits counted {', '.join(f'{e:g}' for e in exclusions)} s apart: the drive has too few "
                       "30 s apart")
    if train_view:
        reasons.insert(0, f"a {view['fov_deg']:g} degree field of view: bspr encodes across it")
    elif view:
        reasons.insert(0, f"a {view['fov_deg']:g} degree field of view, but the bundled weights do better all around "
                          "than across it on the check part: fine-tuned all around")
    figures = (f"recall@1 {best['recall_at_1']:.3f} and max-F1 {best['max_f1']:.3f} ({best['ranking']}) against "
               f"the bundled weights' {bundled['recall_at_1']:.3f} and {bundled['max_f1']:.3f} "
               f"({_described(bundled, view)})")
    reasons.append(f"adapted weights kept: {figures}" if adapted_wins else
                   f"bundled weights kept: the adapted weights do not beat them on the check part by more than "
                   f"noise (one more revisit found, or max-F1 up by min_f1_gain; neither lower), {figures}")
    return reasons


def _described(option: dict, view: dict) -> str:
    return option["ranking"] + (", across the view" if option["view"] else ", all around" if view else "")


def _build_hint(checkpoint: Path | None, ranking: str, view: dict) -> str:
    """`view`: the bundled weights' view option (a checkpoint carries its own)."""
    options = [f"--option checkpoint={checkpoint}"] if checkpoint else []
    options += [f"--option fov_deg={view['fov_deg']:g}"] if view else []
    options += ["--no-rerank"] if ranking == "cosine" else []
    return " ".join(["lidarplace build --sequence DRIVE --db DB", *options])


def _plot(history: list[dict], bundled: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    epochs = np.arange(1, len(history) + 1)
    figure, axes = plt.subplots(1, 2, figsize=(9, 3.5), sharey=True)
    for axis, metric, title in zip(axes, ("recall_at_1", "max_f1"), ("check recall@1", "check max-F1"),
                                   strict=True):
        for ranking, colour in zip(RANKINGS, ("tab:blue", "tab:red"), strict=True):
            axis.plot(epochs, [scores[ranking][metric] for scores in history], "o-", color=colour,
                      label=f"adapted, {ranking}")
            axis.axhline(bundled[ranking][metric], color=colour, linestyle="--", label=f"bundled, {ranking}")
        axis.set_title(title)
        axis.set_xlabel("epoch")
        axis.set_ylim(0, 1.02)
    axes[0].legend(loc="lower right", fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)
