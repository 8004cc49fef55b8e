"""/v1/databases/{name}/query: a scan in, the top-N places with poses and the timings of each step out."""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from typing import Literal

import faiss
import numpy as np
from fastapi import APIRouter, Depends, Query, Request
from fastapi.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException

from lidarplace.index import DatabaseError, PlaceFilter
from lidarplace.localisation.locate import POSE_METHODS, check_pose_method, check_window, locate, window_poses
from lidarplace.localisation.place_scans import PlaceScans
from lidarplace.localisation.verify import VerificationError
from lidarplace.models.apr_config import AprError
from lidarplace.scans.poses import from_rows
from lidarplace.service.auth import require_read
from lidarplace.service.errors import Conflict, MalformedScan, Unprocessable
from lidarplace.service.routers.common import databases_of, pose_list, settings_of
from lidarplace.service.routers.places import SCAN_BODY
from lidarplace.service.scans import decode_body, scan_format
from lidarplace.service.schemas import Match, PoseEstimate, PoseEstimates, QueryResult, Verification

MAX_PREVIEW = 20_000
MAX_WINDOW_SCANS = 16  # files of a multipart query: the query scan and earlier ones

router = APIRouter(prefix="/v1/databases/{name}", tags=["query"])
DEFAULT_VERIFY_TOP = 1  # registration takes about a second a candidate on 2 busy cores
QUERY_BODY = {"requestBody": {
    "description": "One scan; or, for a pose model with a window, a multipart body of the scan, earlier scans of the "
                   "same drive (oldest first) and their odometry.", "required": True,
    "content": {"application/octet-stream": SCAN_BODY["requestBody"]["content"]["application/octet-stream"],
                "multipart/form-data": {"schema": {"type": "object", "required": ["scan"], "properties": {
                    "scan": {"type": "string", "format": "binary", "description": "The query scan."},
                    "earlier": {"type": "array", "items": {"type": "string", "format": "binary"},
                                "description": "Earlier scans of the drive, oldest first."},
                    "odometry": {"type": "string", "description": "JSON: one pose per scan (earlier ones first, "
                                 "the query's last) in any one frame, each 4x4 or the 12 values of a KITTI line."},
                    "times": {"type": "string", "description": "Optional JSON: one time (s) per scan in the same "
                              "order, checked to be increasing."}}}}}}}


def place_filter(sessions, time_from, time_to, near_x, near_y, radius) -> PlaceFilter | None:
    if (near_x is None) != (near_y is None) or (near_x is None) != (radius is None):
        raise Unprocessable("a position filter needs near_x, near_y and radius (metres) together")
    if time_from is not None and time_to is not None and time_from > time_to:
        raise Unprocessable(f"time_from {time_from} is after time_to {time_to}")
    if not (sessions or time_from is not None or time_to is not None or radius is not None):
        return None
    return PlaceFilter(sessions=sessions or None,
                       time_range=None if time_from is None and time_to is None else (time_from, time_to),
                       near=None if near_x is None else (near_x, near_y), radius=radius)


@router.post("/query", dependencies=[Depends(require_read)], openapi_extra=QUERY_BODY)
async def query(
    request: Request,
    name: str,
    top_n: int | None = Query(None, ge=1, description="Places to return (default 5, setting default_top_n)."),
    format: str | None = Query(None, description="Scan format; default: from the content type or the bytes."),
    session: list[str] = Query([], description="Only places of these sessions (repeatable)."),
    time_from: float | None = Query(None, allow_inf_nan=False, description="Only places at or after (s)."),
    time_to: float | None = Query(None, allow_inf_nan=False, description="Only places at or before (s)."),
    near_x: float | None = Query(None, allow_inf_nan=False, description="Prior position x (m, world frame)."),
    near_y: float | None = Query(None, allow_inf_nan=False, description="Prior position y (m, world frame)."),
    radius: float | None = Query(None, gt=0, allow_inf_nan=False, description="Prior radius (m, 2-D)."),
    verify_top: int | None = Query(None, ge=0, le=10, description="Top places registered to estimate the query's "
                                   "pose; default 1 where the database keeps place scans, else 0 (no pose)."),
    preview: int = Query(0, ge=0, le=MAX_PREVIEW, description="Also return the sensor-frame x, y of this many of "
                         "the scan's points, evenly drawn (for drawing it; 0: none)."),
    pose_method: Literal[POSE_METHODS] | None = Query(None, description="The kind of pose model the map-free pose "
                                                      "must come from; refused (409) where the database's is "
                                                      "another or it has none."),
) -> QueryResult:
    settings = settings_of(request)
    top_n = top_n or settings.default_top_n
    if top_n > settings.max_top_n:
        raise Unprocessable(f"top_n is {top_n}; at most {settings.max_top_n} (setting max_top_n)")
    where = place_filter(session, time_from, time_to, near_x, near_y, radius)
    databases = databases_of(request)
    content_type = request.headers.get("content-type") or ""
    # the body first, so that no answer (a 404 among them) leaves part of a request unread on the connection
    if content_type.startswith("multipart/form-data"):
        window = await _window_parts(request, format)
    else:
        window = ScanWindowParts([(await request.body(), scan_format(format, content_type), "query scan")], None)
    with databases.reading(name) as database:
        batcher = databases.batcher(database)
        if verify_top is None:
            verify_top = DEFAULT_VERIFY_TOP if PlaceScans(database.path).voxel_size is not None else 0
        pose_model = databases.pose_model(name, database)
        try:
            check_pose_method(pose_model, pose_method)
        except AprError as error:
            raise Conflict(f"database {name!r}: {error}") from None
        if len(window.scans) > 1:
            try:
                check_window(pose_model, len(window.scans), window.times)
            except AprError as error:
                raise Unprocessable(f"database {name!r}: {error}") from None
        return await run_in_threadpool(_answer, name, database, batcher, window, settings, top_n, where,
                                       min(verify_top, top_n), pose_model, preview)


@dataclass
class ScanWindowParts:
    scans: list[tuple[bytes, str | None, str]]  # (bytes, format or None, name) of each scan, the query's last
    odometry: np.ndarray | None  # (K, 4, 4) where earlier scans came
    times: np.ndarray | None = None  # (K,) seconds, where the client sent them


async def _window_parts(request: Request, format: str | None) -> ScanWindowParts:
    """A multipart query: the scan (part `scan`), earlier scans of the same drive (parts `earlier`, oldest first),
    `odometry` (JSON: one pose per scan, the earlier ones first, each 4x4 or the 12 values of a KITTI line) and
    optionally `times` (JSON: one time in seconds per scan, in the same order)."""
    try:
        form = await request.form(max_files=MAX_WINDOW_SCANS, max_fields=4)
    except HTTPException as error:  # what Starlette makes of the multipart parser's errors, e.g. too many files
        raise MalformedScan(f"unreadable multipart body ({error.detail}); expected parts scan, earlier (repeatable), "
                            f"odometry and times, at most {MAX_WINDOW_SCANS} scans") from None
    unknown = set(form.keys()) - {"scan", "earlier", "odometry", "times"}
    if unknown:
        raise Unprocessable(f"unknown parts {sorted(unknown)}; expected scan, earlier (repeatable), odometry and "
                            "times")
    files = [(key, part) for wanted in ("earlier", "scan") for key, part in form.multi_items() if key == wanted]
    if len(form.getlist("scan")) != 1 or any(isinstance(part, str) for _, part in files):
        raise MalformedScan("a multipart query takes one file part named 'scan' and files named 'earlier'")
    scans = [(await part.read(), scan_format(format, part.content_type), f"{key} {part.filename or ''}".strip())
             for key, part in files]
    odometry = form.get("odometry")
    if len(scans) > 1:
        if odometry is None:
            raise Unprocessable("earlier scans need their poses: a part 'odometry', one pose per scan (earlier ones "
                                "first, the query's last) in any one frame")
        try:
            odometry = np.asarray(json.loads(odometry), np.float64)
            if odometry.shape[1:] == (12,):  # KITTI lines
                odometry = from_rows(odometry)
            window_poses(odometry, len(scans))  # refuses what is not one rigid pose per scan
        except (ValueError, TypeError, AprError) as error:
            raise Unprocessable(f"odometry: {error}; expected a JSON list of {len(scans)} poses (4x4 or 12 values)") \
                from None
    times = form.get("times")
    if times is not None:
        if len(scans) == 1:
            raise Unprocessable("times order the scans of a window; with the query scan alone, send none")
        try:
            times = np.asarray(json.loads(times), np.float64)
        except (ValueError, TypeError) as error:
            raise Unprocessable(f"times: {error}; expected a JSON list of {len(scans)} numbers (seconds, the "
                                "earlier scans' first)") from None
    return ScanWindowParts(scans, odometry if len(scans) > 1 else None, times)


def _verified(located) -> PoseEstimate | None:
    best = located.verification.best
    if best is None or best.world_T_query is None:
        return None
    method = "registration, " + ("calibrated" if located.verification.calibrated else "uncalibrated fitness and peak")
    if located.pose_source == "verified_near_apr":
        method = f"{method}, against a place near the APR pose"
    return PoseEstimate(pose=pose_list(best.world_T_query), confidence=best.confidence, method=method,
                        reference_id=best.match.id)


def _apr(located) -> PoseEstimate | None:
    if located.apr_pose is None:
        return None
    window = f", window of {located.apr_scans} scans" if located.apr_scans > 1 else ""
    return PoseEstimate(pose=pose_list(located.apr_pose), confidence=located.apr_confidence,
                        method=f"{located.apr_method}{window}, "
                               f"{'calibrated' if located.apr_calibrated else 'uncalibrated'}")


def _verification(candidate) -> Verification | None:
    if candidate is None:
        return None
    registration = candidate.registration
    return Verification(confidence=candidate.confidence, verified=candidate.verified, fitness=registration.fitness,
                        peak=registration.peak, inlier_rmse_m=registration.inlier_rmse,
                        world_T_query=pose_list(candidate.world_T_query))


def _answer(name, database, batcher, window: ScanWindowParts, settings, top_n, where, verify_top, pose_model,
            preview) -> QueryResult:
    faiss.omp_set_num_threads(settings.search_threads)  # OpenMP's thread count is per calling thread
    clock = [time.perf_counter()]

    def lap() -> float:
        clock.append(time.perf_counter())
        return 1e3 * (clock[-1] - clock[-2])

    timings = {}
    *earlier, scan = [decode_body(data, chosen, settings.max_points, source) for data, chosen, source in window.scans]
    timings["decode"] = lap()
    points = np.ascontiguousarray(scan.points)  # finite float32 already; encoders crop and voxelise themselves
    timings["preprocess"] = lap()
    description = batcher.describe(points)
    timings["encode"] = lap()
    if verify_top or pose_model is not None:
        try:
            located = locate(database, batcher.encoder, points, k=top_n, verify_top=verify_top, where=where,
                             pose_model=pose_model, description=description, earlier=[s.points for s in earlier],
                             odometry=window.odometry)
        except (DatabaseError, VerificationError) as error:
            raise Conflict(f"cannot verify the top places of database {name!r}: {error}; pass verify_top=0 "
                           "for places without a pose") from None
        except AprError as error:
            raise MalformedScan(f"database {name!r}'s pose model cannot use this scan: {error}") from None
        lap()
        seconds = located.seconds
        timings.update(search=1e3 * seconds["search"], verify=1e3 * seconds["registration"])
        if "apr" in seconds:
            timings["apr"] = 1e3 * seconds["apr"]
        found, ranked_by = located.matches, located.ranked_by
        estimates = PoseEstimates(verified=_verified(located), apr=_apr(located))
        checked = {c.match.id: c for c in located.verification.candidates}
    else:
        found = database.search_descriptions(batcher.encoder, [description], k=top_n, where=where)[0]
        timings["search"] = lap()
        estimates, checked, ranked_by = PoseEstimates(), {}, "descriptor"
        timings["verify"] = 0.0
    timings["total"] = 1e3 * (clock[-1] - clock[0])
    matches = [
        Match(rank=rank, id=m.place.id, session=m.place.session, frame=m.place.frame, timestamp=m.place.timestamp,
              pose=pose_list(m.place.pose), source=m.place.source, score=m.score, distance=m.distance,
              yaw_deg=None if m.yaw is None else math.degrees(m.yaw),
              verification=_verification(checked.get(m.place.id)))
        for rank, m in enumerate(found, start=1)
    ]
    drawn = points[::max(1, -(-len(points) // preview)), :2].round(2).tolist() if preview else None
    return QueryResult(database=name, points=len(scan), matches=matches, ranked_by=ranked_by, pose_estimates=estimates,
                       timings_ms=timings, preview=drawn)
