"""A pose for a query scan: retrieve places, verify the top candidates by registration, fall back to the map-free
pose model.

A `Localiser` holds what answers the queries of one database: its encoder (or the service's batcher in front of
it), its calibration, its place scans, its pose model and the tunables of `LocaliseConfig`. `Localiser.locate` is
the one path of a query, from HTTP, the command line and the benchmarks; it validates each input once.

Where no retrieved place verifies and there is a map-free pose, the places within `apr_search_radius` of it are
searched and the best of them registered from it; a query that nothing verifies gets the map-free pose itself,
and without a pose model no pose. `Located.pose_source` says where the pose came from: "verified" (registration
against a retrieved place), "verified_near_apr" (against a place found near the map-free pose), "apr" or "none";
`Located.confidence`, the probability that the pose is within 2 m and 5 deg of the truth: the verified
candidate's (`Calibration.probability`) or the map-free model's, a probability where `Located.calibrated`.

Once a registration verifies the pose, the answer's places are the `top_n` nearest that pose (`Located.ranked_by`
"pose", else "descriptor") among the retrieved ones and the best-ranked `pose_neighbours` within
`pose_neighbourhood` of it: on a revisit in another lane a descriptor finds the stretch of road but ranks frames a
few metres along it first, while the registered pose is within centimetres (docs/experiments/
2026-12-23-lateral-revisits.md).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np
from pydantic import Field

from lidarplace.config import Config
from lidarplace.index.database import Match, PlaceDatabase
from lidarplace.index.errors import DatabaseError
from lidarplace.index.store import PlaceFilter
from lidarplace.localisation.place_scans import PlaceScans
from lidarplace.localisation.verify import Calibration, RegistrationConfig, Verification, verify
from lidarplace.models.encoder import Description, Encoder, EncoderError, encoder_from_identity
from lidarplace.models.pose_common import WindowError
from lidarplace.scans.poses import PoseFileError, check_poses
from lidarplace.scans.sequence import Sequence
from lidarplace.timing import Stopwatch

POSE_METHODS = ("apr-bica", "scene-coordinates")  # the `method` of each kind of pose model
DEFAULT_VERIFY_TOP = 3  # places registered, until one verifies, where the database keeps place scans (docs/pose.md)


class PoseMethodError(ValueError):
    """A query asks for a pose from a kind of pose model that the database does not have."""


class PoseModel(Protocol):
    method: str  # what answers: "scene-coordinates" or "apr-bica"
    calibrated: bool  # whether predict's confidence is a calibrated probability
    place_hash: str | None  # config hash of the encoder whose descriptor predict can take, if any

    def predict(self, points: np.ndarray, place: np.ndarray | None = None) -> tuple[np.ndarray, float]: ...


class LocaliseConfig(Config):
    """How a query is answered."""

    top_n: int = Field(5, ge=1, description="Places an answer returns.")
    verify_top: int | None = Field(None, ge=0, description=(
        f"Of those, how many are registered to verify the pose (at most top_n); default {DEFAULT_VERIFY_TOP} where "
        "the database keeps place scans, else 0."))
    register_all: bool = Field(False, description="Register all verify_top places and keep the most confident "
                                                  "verified one; false: stop at the first place that verifies.")
    apr_search_radius: float = Field(10.0, gt=0, description="Metres around the map-free position searched when no "
                                                             "retrieved place verifies.")
    apr_seeded: int = Field(2, ge=0, description="Places near the map-free pose registered then.")
    apr_hypotheses: int = Field(3, ge=1, description=(
        "Map-free hypotheses (the pose model's best few distinct poses, e.g. the road's other lane turned around) "
        "whose nearby places are registered then, in turn: apr_seeded near the first, one near each other."))
    pose_neighbourhood: float = Field(5.0, gt=0, description="Metres (2-D) around a verified pose whose places join "
                                                             "the answer.")
    pose_neighbours: int = Field(20, ge=0, description="Of those, the best-ranked that can.")


@dataclass(frozen=True)
class Located:
    matches: list[Match]
    verification: Verification
    pose: np.ndarray | None  # world_T_query: from the best verified candidate, else the map-free pose
    pose_source: str  # "verified", "verified_near_apr", "apr" or "none"
    confidence: float  # of `pose`: P(within 2 m and 5 deg) where `calibrated`
    apr_pose: np.ndarray | None = None
    apr_confidence: float | None = None
    apr_calibrated: bool = False
    apr_method: str | None = None
    timings_ms: dict = field(default_factory=dict)  # encode, search, apr, verify
    apr_scans: int = 0  # scans the map-free pose came from: 1, or a window's
    retrieved: list[Match] = field(default_factory=list)  # the places as the descriptor ranked them

    @property
    def calibrated(self) -> bool:
        """Whether `confidence` is a calibrated probability: a verified pose's always (the database's calibration,
        else the default model), a map-free pose's where its model was calibrated."""
        return self.pose_source.startswith("verified") or (self.pose_source == "apr" and self.apr_calibrated)

    @property
    def ranked_by(self) -> str:
        """The order of `matches`: "pose" (nearest the verified pose first) where one verified, else "descriptor"."""
        return "pose" if self.pose_source.startswith("verified") else "descriptor"


def check_pose_model_fits(database: PlaceDatabase, pose_model) -> None:
    """Refuse a pose model trained on another map: most of the database's places must lie within the map box its
    pose normalisation was fitted on (the mean plus or minus the largest deviation, with 20% to spare)."""
    positions = database.positions()
    if not len(positions):
        return
    mean, scale = np.asarray(pose_model.normalisation.mean[:2]), pose_model.normalisation.scale
    inside = np.all(np.abs(positions - mean) <= 1.2 * scale, axis=1).mean()
    if inside < 0.5:
        centre = np.median(positions, axis=0)
        raise DatabaseError(
            f"{database.path}: the pose model was trained on a map around ({mean[0]:.0f}, {mean[1]:.0f}) within "
            f"{scale:.0f} m, but {1 - inside:.0%} of the database's places lie outside it (around ({centre[0]:.0f}, "
            f"{centre[1]:.0f})); expected the pose model trained for this database's map")


def database_encoder(database: PlaceDatabase, options: dict | None = None) -> Encoder:
    """The encoder that built the database, from `options` (e.g. the checkpoint it was built with) or else
    from its manifest, checked against the manifest's config hash."""
    try:
        return encoder_from_identity(database.manifest["encoder"], options or None)
    except EncoderError as error:
        raise DatabaseError(f"{database.path}: {error}; pass the options it was built with, e.g. "
                            "--encoder-option checkpoint=FOLDER") from None


def check_pose_method(pose_model: PoseModel | None, wanted: str | None) -> None:
    """Refuse a request for a pose from a kind of model (`wanted`, one of POSE_METHODS) that the database's is not."""
    if wanted is None or (pose_model is not None and pose_model.method == wanted):
        return
    if wanted not in POSE_METHODS:
        raise PoseMethodError(f"unknown pose method {wanted!r}; expected one of {', '.join(POSE_METHODS)}")
    have = "the database has no pose model" if pose_model is None else \
        f"the database's pose model is {pose_model.method}"
    raise PoseMethodError(f"the request asks for pose method {wanted}, but {have}")


def window_poses(odometry, scans: int, times=None) -> np.ndarray:
    """(K, 4, 4): each scan of a window in the newest one's frame, from their poses in any one frame (newest last),
    refusing what is not one rigid pose per scan, and `times` (s, one per scan, if given) not oldest first."""
    odometry = np.asarray(odometry, np.float64)
    if odometry.shape != (scans, 4, 4):
        raise WindowError(f"odometry: expected {scans} poses, one 4x4 per scan of the window (newest last), got "
                          f"an array of shape {odometry.shape}")
    try:
        check_poses(odometry, "odometry")
    except PoseFileError as error:
        raise WindowError(str(error)) from None
    if np.abs(odometry[:, 3] - [0, 0, 0, 1]).max() > 1e-9:
        raise WindowError("odometry: a pose's last row is not 0 0 0 1")
    if times is not None:
        _check_times(np.asarray(times, np.float64), scans)
    return np.linalg.inv(odometry[-1]) @ odometry


def _check_times(times: np.ndarray, scans: int) -> None:
    if times.shape != (scans,) or not np.isfinite(times).all():
        raise WindowError(f"expected one finite time per scan of the window ({scans}, oldest first, the query's "
                          f"last), got {times.tolist() if times.size <= scans + 2 else f'an array of {times.shape}'}")
    backwards = np.flatnonzero(np.diff(times) <= 0)
    if len(backwards):
        i = int(backwards[0])
        raise WindowError(f"the window's scans are out of time order: scan {i + 2} at {times[i + 1]:.6f} s is not "
                          f"after scan {i + 1} at {times[i]:.6f} s; expected the earlier scans oldest first and the "
                          "query last")


class Localiser:
    """Answers the queries of one database. `describe` (default: the encoder's) makes the query's description,
    e.g. the service's batcher, which encodes concurrent queries together."""

    def __init__(self, database: PlaceDatabase, encoder: Encoder, pose_model: PoseModel | None = None,
                 calibration: Calibration | None = None, config: LocaliseConfig = LocaliseConfig(),
                 registration: RegistrationConfig = RegistrationConfig(),
                 describe: Callable[[np.ndarray], Description] | None = None):
        self.database, self.encoder, self.pose_model = database, encoder, pose_model
        self.scans = PlaceScans(database.path)
        self.keeps_place_scans = self.scans.voxel_size is not None
        self.calibration = Calibration.load(database.path) if calibration is None else calibration
        self.config, self.registration = config, registration
        self.describe = describe or encoder.describe
        # the database's encoder (checked against its manifest by the search) makes the descriptor the pose model
        # takes where they agree: no need to compute it again
        self._shares_place = pose_model is not None and \
            pose_model.place_hash == database.manifest["encoder"]["config_hash"]

    def locate(self, points: np.ndarray, *, top_n: int | None = None, verify_top: int | None = None,
               where: PlaceFilter | None = None, earlier: list[np.ndarray] = (), odometry=None, times=None,
               pose_method: str | None = None, stopwatch: Stopwatch | None = None) -> Located:
        """Top places of a scan, the first `verify_top` of them registered, and the query's pose. `earlier`: scans
        of the same drive before this one (oldest first) for a pose model with a window, with `odometry`, the
        (K, 4, 4) poses of all of them and this one last, in any one frame, and optionally their `times` (s).
        `stopwatch`: where the steps are timed (encode, search, apr, verify)."""
        top_n = self.config.top_n if top_n is None else top_n
        if verify_top is None:
            verify_top = self.config.verify_top
        if verify_top is None:
            verify_top = DEFAULT_VERIFY_TOP if self.keeps_place_scans else 0
        if int(verify_top) != verify_top or verify_top < 0 or int(top_n) != top_n or top_n < 1:
            raise DatabaseError(f"expected top_n >= 1 and verify_top >= 0, integers; got {top_n} and {verify_top}")
        verify_top = min(verify_top, top_n)
        check_pose_method(self.pose_model, pose_method)
        newest_T_scans = None
        if len(earlier):
            if self.pose_model is None:
                raise WindowError("the database has no pose model: earlier scans are for one with a window; send "
                                  "the query scan alone")
            if not hasattr(self.pose_model, "predict_window"):  # a model with one checks the window's size itself
                raise WindowError(f"this pose model ({self.pose_model.method}) takes one scan; send the query scan "
                                  "alone")
            if odometry is None:
                raise WindowError("earlier scans need their poses: odometry, one pose per scan (earlier ones first, "
                                  "the query's last) in any one frame")
            newest_T_scans = window_poses(odometry, len(earlier) + 1, times)
        elif times is not None or odometry is not None:
            raise WindowError("odometry and times order the scans of a window; with the query scan alone, send none")
        watch = Stopwatch() if stopwatch is None else stopwatch
        with watch.step("encode"):
            description = self.describe(points)
        with watch.step("search"):
            matches = self._search(description, top_n, where)
        apr_pose, apr_confidence, prior_yaws, later_hypotheses = None, None, None, []
        if self.pose_model is not None:
            with watch.step("apr"):
                place = description.vector if self._shares_place else None
                if newest_T_scans is not None:
                    apr_pose, apr_confidence = self.pose_model.predict_window([*earlier, points], newest_T_scans, place)
                elif hasattr(self.pose_model, "predict_hypotheses"):  # the first is predict's; the others for below
                    (apr_pose, apr_confidence), *others = self.pose_model.predict_hypotheses(
                        points, place, self.config.apr_hypotheses)
                    later_hypotheses = [pose for pose, _ in others]
                else:
                    apr_pose, apr_confidence = self.pose_model.predict(points, place)
            prior_yaws = [_relative_yaw(match, apr_pose) for match in matches[:verify_top]]
        verification, best, source = Verification([], self.calibration.calibrated), None, "verified"
        watch.ms.setdefault("verify", 0.0)  # a query that registers nothing spends no time on it
        if verify_top:
            with watch.step("verify"):
                verification = verify(points, matches[:verify_top], self.scans, self.calibration, self.registration,
                                      prior_yaws, until_verified=not self.config.register_all)
                best = verification.best
                if best is None and apr_pose is not None:
                    seeded = self._verify_near(points, description, [apr_pose, *later_hypotheses], where,
                                               {m.id for m in matches[:verify_top]})
                    verification = replace(verification, candidates=verification.candidates + seeded.candidates,
                                           seeded=len(seeded.candidates))
                    best, source = seeded.best, "verified_near_apr"
        retrieved = matches
        if best is not None and best.world_T_query is not None:
            pose, confidence = best.world_T_query, best.probability
            with watch.step("search"):
                nearby = self._places_near(description, pose, self.config.pose_neighbourhood,
                                           self.config.pose_neighbours, where)
            known = {match.id for match in matches}
            matches = nearest_first(matches + [m for m in nearby if m.id not in known], pose)[:top_n]
        elif apr_pose is not None:
            pose, source, confidence = apr_pose, "apr", float(apr_confidence)
        else:
            pose, source, confidence = None, "none", 0.0
        model = self.pose_model
        calibrated = model is not None and (model.window.confidence.calibrated if len(earlier) else model.calibrated)
        return Located(matches, verification, pose, source, confidence, apr_pose, apr_confidence, calibrated,
                       model and model.method, dict(watch.ms), len(earlier) + 1 if model is not None else 0,
                       retrieved)

    def locate_sequence(self, sequence: Sequence, frames: list[int] | None = None,
                        progress: Callable[[int, int], None] | None = None, **query) -> list[Located]:
        """`locate` for each of `frames` (default: all) of a sequence; places of the sequence's own session are left
        out, so a session is never matched against itself."""
        frames = list(range(len(sequence))) if frames is None else list(frames)
        others = [session for session in self.database.sessions() if session != sequence.name]
        if not others:
            raise DatabaseError(f"{self.database.path}: holds no session other than {sequence.name!r}; "
                                "expected places of another session to locate against")
        where = PlaceFilter(sessions=others)
        located = []
        for done, frame in enumerate(frames, 1):
            located.append(self.locate(sequence.read(frame).points, where=where, **query))
            if progress is not None:
                progress(done, len(frames))
        return located

    def _search(self, description: Description, k: int, where: PlaceFilter | None) -> list[Match]:
        return self.database.search_descriptions(self.encoder, [description], k=k, where=where)[0]

    def _places_near(self, description: Description, pose: np.ndarray, radius: float, count: int,
                     where: PlaceFilter | None) -> list[Match]:
        """The `count` best-ranked places within `radius` (2-D) of a pose; a `near` of `where` gives way to it."""
        around = replace(where or PlaceFilter(), near=(float(pose[0, 3]), float(pose[1, 3])), radius=radius)
        return self._search(description, count, around)

    def _near_apr(self, description: Description, apr_pose: np.ndarray, where: PlaceFilter | None,
                  registered: set[int], count: int | None = None) -> list[Match]:
        """The `count` (default `apr_seeded`) best-ranked places within `apr_search_radius` of a map-free position
        not registered yet."""
        count = self.config.apr_seeded if count is None else count
        found = self._places_near(description, apr_pose, self.config.apr_search_radius, count + len(registered),
                                  where)
        return [match for match in found if match.id not in registered][:count]

    def _verify_near(self, points: np.ndarray, description: Description, seeds: list[np.ndarray],
                     where: PlaceFilter | None, registered: set[int]) -> Verification:
        """Places near each map-free hypothesis in turn registered from it (`apr_seeded` near the first, one near
        each other), until one verifies."""
        candidates = []
        for index, seed in enumerate(seeds):
            near = self._near_apr(description, seed, where, registered, None if index == 0 else 1)
            registered = registered | {match.id for match in near}
            found = verify(points, near, self.scans, self.calibration, self.registration,
                           [_relative_yaw(match, seed) for match in near],
                           until_verified=not self.config.register_all)
            candidates += found.candidates
            if found.best is not None:
                break
        return Verification(candidates, self.calibration.calibrated)


def nearest_first(matches: list[Match], world_T_query: np.ndarray) -> list[Match]:
    """The matches ordered by their place's distance to the query's position (3-D), ties and places without a
    pose (last) in their order."""
    def metres(match: Match) -> float:
        pose = match.place.pose
        return np.inf if pose is None else float(np.linalg.norm(pose[:3, 3] - world_T_query[:3, 3]))

    return sorted(matches, key=metres)


def _relative_yaw(match: Match, world_T_query: np.ndarray) -> float | None:
    if match.place.pose is None:
        return None
    relative = np.linalg.inv(match.place.pose) @ world_T_query
    return float(np.arctan2(relative[1, 0], relative[0, 0]))
