"""Request and response bodies of the HTTP API, apart from the storage types of `lidarplace.index`."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field

from lidarplace.models.encoder import DEFAULT_ENCODER

NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"

Pose = list[list[float]]  # 4x4 world_T_sensor, row-major


class DatabaseCreate(BaseModel):
    name: str = Field(pattern=NAME_PATTERN, description="Letters, digits, '_', '.', '-'; at most 64.")
    encoder: str = Field(DEFAULT_ENCODER, description="A registered encoder (GET /v1/encoders).")
    options: dict[str, Any] = Field({}, description="The encoder's config fields.")
    index: Literal["faiss", "milvus"] = Field("faiss", description="Where the vectors live: the database's own FAISS "
                                              "index, or a collection at the service's milvus_uri.")
    place_scans: bool = Field(True, description="Keep a downsampled copy of each place added (about 90 KB for a "
                              "KITTI HDL-64 scan), so that queries are registered onto their places; false keeps "
                              "none.")


class EncoderIdentity(BaseModel):
    name: str
    version: str
    config: dict[str, Any]
    config_hash: str = Field(description="sha256 of the config and, for a learned encoder, its weights' bytes.")
    dim: int
    checkpoint: str | None = Field(None, description="The checkpoint folder the database was built from, where "
                                   "one was given (its weights are in config_hash); none: the bundled weights.")


class DatabaseInfo(BaseModel):
    name: str
    places: int
    sessions: list[str]
    encoder: EncoderIdentity
    index_type: str
    size_bytes: int


class PlaceInfo(BaseModel):
    id: int
    session: str
    frame: int
    timestamp: float | None
    pose: Pose | None
    source: str | None


class Trajectory(BaseModel):
    """The places that have a pose, in plan view, as columns (one entry per place, by session and frame)."""

    ids: list[int]
    sessions: list[str]
    frames: list[int]
    timestamps: list[float | None]
    x: list[float]
    y: list[float]


class PlacesAdded(BaseModel):
    ids: list[int]
    timings_ms: dict[str, float]


class PlaceMetadata(BaseModel):
    """One scan of a multipart batch: its metadata, in the order of the `scans` parts."""

    session: str = Field(min_length=1, max_length=256)
    frame: int = Field(ge=0)
    timestamp: float | None = None
    pose: list[float] | None = Field(None, description="12 (3x4) or 16 (4x4) row-major values, world_T_sensor.")


class Verification(BaseModel):
    """The registration of the query against one place (only for the places that were verified)."""

    confidence: float
    verified: bool
    fitness: float
    peak: float = Field(description="Share of the fitness lost 2 m off the alignment: high for a right one.")
    inlier_rmse_m: float
    world_T_query: Pose | None


class Match(PlaceInfo):
    rank: int
    score: float = Field(description="Cosine similarity of the descriptors.")
    distance: float = Field(description="The encoder's exact distance when it re-ranks, else 1 - score.")
    yaw_deg: float | None = Field(None, description="candidate_R_query = Rz(yaw), from the re-ranker.")
    verification: Verification | None = None


class PoseEstimate(BaseModel):
    pose: Pose = Field(description="The query's estimated world_T_sensor.")
    confidence: float
    method: str
    reference_id: int | None = None


class BestPose(BaseModel):
    """The one pose the service stands behind: the verified one where a registration verifies, else the map-free
    one."""

    pose: Pose = Field(description="The query's estimated world_T_sensor.")
    source: Literal["verified", "verified_near_apr", "apr"] = Field(
        description="verified: registration against a retrieved place; verified_near_apr: against a place near "
        "the map-free pose; apr: the map-free pose model's.")
    confidence: float = Field(description="Where calibrated, the probability that the pose is within 2 m and 5 deg "
                              "of the truth, whichever its source; else the pose model's own score.")
    calibrated: bool = Field(description="Whether confidence is such a probability: a verified pose's always (the "
                             "database's calibration, else the default model), a map-free pose's where its model "
                             "was calibrated on a validation session.")
    method: str = Field(description="What gave the pose and its confidence.")
    reference_id: int | None = Field(None, description="The place a verified pose was registered against.")


class PoseEstimates(BaseModel):
    best: BestPose | None = Field(None, description="The pose to use; none: nothing verified and no pose model.")
    apr: PoseEstimate | None = Field(None, description="Absolute pose regression, where the database has one.")
    verified: PoseEstimate | None = Field(None, description="The best verified registration against the top places.")


class QueryResult(BaseModel):
    database: str
    points: int
    matches: list[Match]
    ranked_by: Literal["descriptor", "pose"] = Field(
        "descriptor", description="The order of matches: by descriptor distance, or, once a registration verified "
        "the query's pose, nearest that pose first.")
    pose_estimates: PoseEstimates
    timings_ms: dict[str, float] = Field(description="Milliseconds of each step: decode, encode, search, apr (with a "
                                                     "pose model), verify, and the total.")
    preview: list[list[float]] | None = Field(None, description="Sensor-frame (x, y) of some of the scan's points, "
                                              "where the query asked for a preview.")


JobKind = Literal["build", "evaluate", "calibrate", "train", "adapt"]
JobState = Literal["queued", "running", "succeeded", "failed", "cancelled", "interrupted"]


class BuildParams(BaseModel):
    sequence: str = Field(description="A sequence folder under one of the configured job roots.")
    database: str = Field(pattern=NAME_PATTERN)
    encoder: str | None = Field(None, description="Default: the database's own encoder, "
                                                  f"{DEFAULT_ENCODER} for a new one.")
    options: dict[str, Any] = {}
    every: int = Field(1, ge=1)
    batch_size: int = Field(32, ge=1, le=4096)
    session: str | None = Field(None, min_length=1, max_length=256)
    rerank: bool = Field(True, description="A new database re-ranks queries by the encoder's exact distance; "
                                           "false: by cosine alone. A database continued must keep its own.")
    place_scans: bool = Field(True, description="Keep a downsampled copy of each place's scan (about 90 KB for a "
                              "KITTI HDL-64 scan), so that queries are registered and their places ranked by the "
                              "verified pose; false keeps none.")


class EvaluateParams(BaseModel):
    protocol: str = Field(description="A protocol preset (kitti-logg3d, pnv, ...).")
    overrides: dict[str, Any] = Field({}, description="Protocol fields to override.")
    sequence: str | None = Field(None, description="One sequence, for within-sequence protocols.")
    db_sequence: str | None = Field(None, description="Database session, for across-sessions protocols.")
    query_sequence: str | None = None
    encoder: str = DEFAULT_ENCODER
    options: dict[str, Any] = {}
    rerank: bool | None = Field(None, description="Rank by the encoder's own exact distance over cosine candidates "
                                "(true) or by cosine alone (false); default: as a database built with the defaults "
                                "ranks (re-ranked where the encoder can).")
    candidates: int | None = Field(None, ge=1, le=1000, description="Cosine candidates re-ranked; default: as many as "
                                                                    "a database query re-ranks.")
    frame_period: float | None = Field(None, gt=0, description="Seconds between frames without times.txt.")


class CalibrateParams(BaseModel):
    database: str = Field(pattern=NAME_PATTERN, description="A database that keeps place scans.")
    sequence: str = Field(description="A sequence with poses, of another session than the database's places.")
    target_precision: float = Field(0.99, gt=0, lt=1)
    every: int = Field(1, ge=1)
    verify_top: int = Field(3, ge=1, le=10)


class TrainParams(BaseModel):
    """A field left out takes the trainer's default (`lidarplace train --help`), which is not restated here."""

    encoder: Literal["bspr", "logpr"]
    sequences: list[str] = Field(min_length=1, description="Training sequences or simulate outputs.")
    validation: list[str] = []
    epochs: int | None = Field(None, ge=1)
    steps_per_epoch: int | None = Field(None, ge=1)
    batch_size: int | None = Field(None, ge=4)
    learning_rate: float | None = Field(None, gt=0)
    loss: Literal["triplet", "multi-similarity"] | None = None
    network: dict[str, Any] = Field({}, description="Architecture options of the encoder.")
    preprocess: dict[str, Any] = {}
    seed: int | None = None
    init: str | None = Field(None, description="Fine-tune: 'bundled' (the encoder's bundled weights) or a "
                                               "checkpoint folder under the job roots.")
    branch_weight: float | None = Field(None, ge=0)
    positive_radius: float | None = Field(None, gt=0)
    negative_radius: float | None = Field(None, gt=0)
    coarse_weight: float | None = Field(None, ge=0)
    ordered_weight: float | None = Field(None, ge=0)
    ordered_gap: float | None = Field(None, gt=0)
    ordered_margin: float | None = Field(None, gt=0)
    balanced_worlds: bool | None = None
    validation_queries_from: float | None = Field(None, ge=0)


class AdaptParams(BaseModel):
    """Fine-tune the bundled bspr weights on the user's own drives (`lidarplace adapt`); the result's
    `checkpoint`, or `"job:ID"`, is a `checkpoint` option of bspr where the adapted weights won."""

    sequences: list[str] = Field(min_length=1, description="Drives of one sensor with a pose and a time for every "
                                 "frame (loop-closed poses), under the job roots.")
    config: dict[str, Any] = Field({}, description="AdaptConfig fields (`lidarplace config show adapt`: epochs, "
                                   "max_steps, min_steps, batch_size, drift_pairs, min_check_revisits, ...); a field "
                                   "left out keeps its default.")


class JobCreate(BaseModel):
    kind: JobKind
    params: dict[str, Any] = Field(description="BuildParams, EvaluateParams, CalibrateParams, TrainParams or "
                                               "AdaptParams.")


class Job(BaseModel):
    id: str
    kind: str
    state: JobState
    params: dict[str, Any]
    progress: float = Field(description="0 to 1.")
    message: str | None
    result: dict[str, Any] | None
    error: str | None
    created: float
    started: float | None
    finished: float | None
    artifacts: list[str]
