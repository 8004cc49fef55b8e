"""/v1/databases/{name}/query: a scan in, the top-N places with poses and the timings of each step out."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Literal

import faiss
import numpy as np
from fastapi import APIRouter, Depends, Query, Request
from fastapi.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException

from lidarplace.index import PlaceFilter
from lidarplace.localisation.locate import DEFAULT_VERIFY_TOP, POSE_METHODS, Localiser
from lidarplace.scans.poses import from_rows
from lidarplace.service.answers import query_result
from lidarplace.service.auth import require_read
from lidarplace.service.errors import MalformedScan, Unprocessable
from lidarplace.service.routers.common import databases_of, settings_of
from lidarplace.service.routers.places import SCAN_BODY
from lidarplace.service.scans import decode_body, scan_format
from lidarplace.service.schemas import QueryResult
from lidarplace.timing import Stopwatch

MAX_PREVIEW = 20_000
MAX_WINDOW_SCANS = 16  # files of a multipart query: the query scan and earlier ones

router = APIRouter(prefix="/v1/databases/{name}", tags=["query"])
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
                                   f"pose (at most top_n); default {DEFAULT_VERIFY_TOP} where the database keeps "
                                   "place scans, else 0 (no verified pose)."),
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
        localiser = databases.localiser(name, database)
        return await run_in_threadpool(_answer, name, localiser, window, settings, top_n, where, verify_top,
                                       pose_method, preview)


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
    return ScanWindowParts(scans, _json_array(form.get("odometry"), "odometry", len(scans), "poses (4x4 or 12 "
                                              "values)"),
                           _json_array(form.get("times"), "times", len(scans), "numbers (seconds, the earlier scans' "
                                       "first)"))


def _json_array(text: str | None, part: str, scans: int, expected: str) -> np.ndarray | None:
    """A JSON part as a float array; odometry in KITTI lines becomes 4x4 poses."""
    if text is None:
        return None
    try:
        array = np.asarray(json.loads(text), np.float64)
        return from_rows(array) if part == "odometry" and array.shape[1:] == (12,) else array
    except (ValueError, TypeError) as error:
        raise Unprocessable(f"{part}: {error}; expected a JSON list of {scans} {expected}") from None


def _answer(name: str, localiser: Localiser, window: ScanWindowParts, settings, top_n: int, where, verify_top,
            pose_method, preview: int) -> QueryResult:
    faiss.omp_set_num_threads(settings.search_threads)  # OpenMP's thread count is per calling thread
    watch = Stopwatch()
    with watch.step("decode"):
        *earlier, scan = [decode_body(data, chosen, settings.max_points, source)
                          for data, chosen, source in window.scans]
    located = localiser.locate(scan.points, top_n=top_n, verify_top=verify_top, where=where,
                               earlier=[s.points for s in earlier], odometry=window.odometry, times=window.times,
                               pose_method=pose_method, stopwatch=watch)
    return query_result(name, scan.points, located, {**located.timings_ms, "total": watch.total_ms()}, preview)
