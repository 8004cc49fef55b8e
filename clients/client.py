"""A typed Python client of the lidarplace HTTP API (httpx), sync and async, covering every endpoint.

    with LidarplaceClient("http://127.0.0.1:8000") as client:
        result = client.query("demo", "var/sequences/demo/01/velodyne/000010.bin")
        print(result.matches[0].pose)

`AsyncLidarplaceClient` has the same methods as coroutines. A refusal raises `ApiError` with the status and
the server's message. Scans are a path, bytes, or an (N, 3) / (N, 4) array (sent as .npy).
"""

from __future__ import annotations

import asyncio
import io
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from pydantic import TypeAdapter

from lidarplace.models.encoder import DEFAULT_ENCODER
from lidarplace.service.scans import CONTENT_TYPES
from lidarplace.service.schemas import DatabaseInfo, Job, PlaceInfo, PlacesAdded, QueryResult, Trajectory

ScanInput = str | os.PathLike | bytes | np.ndarray
FINAL_STATES = ("succeeded", "failed", "cancelled", "interrupted")
FORMAT_TYPES = {format: media for media, format in CONTENT_TYPES.items() if format}  # a multipart part's type


class ApiError(Exception):
    """The server refused a request: `status`, `kind` (e.g. not_found) and `detail` (what was wrong)."""

    def __init__(self, status: int, kind: str, detail: Any):
        super().__init__(f"{status} {kind}: {detail}")
        self.status, self.kind, self.detail = status, kind, detail


def scan_body(scan: ScanInput, format: str | None = None) -> tuple[bytes, str | None, str]:
    """(bytes, format, file name) of a scan given as a path, bytes or an array."""
    if isinstance(scan, np.ndarray):
        buffer = io.BytesIO()
        np.save(buffer, np.asarray(scan, dtype=np.float32), allow_pickle=False)
        return buffer.getvalue(), format or "npy", "scan.npy"
    if isinstance(scan, bytes | bytearray):
        return bytes(scan), format, "scan"
    path = Path(scan)
    return path.read_bytes(), format, path.name


def _pose_values(pose) -> list[float] | None:
    return None if pose is None else np.asarray(pose, dtype=float).reshape(-1).tolist()


@dataclass
class Call:
    """One request and how to read its answer."""

    method: str
    path: str
    params: dict[str, Any] = field(default_factory=dict)
    json: Any = None
    content: bytes | None = None
    files: list | None = None
    data: dict | None = None
    headers: dict[str, str] = field(default_factory=dict)
    parse: Callable[[httpx.Response], Any] = lambda response: response.json()


def _checked(response: httpx.Response) -> httpx.Response:
    if response.status_code >= 400:
        try:
            body = response.json()
            kind, detail = body.get("error", "error"), body.get("detail", body)
        except (ValueError, AttributeError):
            kind, detail = "error", response.text
        raise ApiError(response.status_code, kind, detail)
    return response


def _model(schema):
    adapter = TypeAdapter(schema)
    return lambda response: adapter.validate_python(response.json())


class _Endpoints:
    """Every endpoint as a `Call`; the sync and async clients differ only in how `_send` sends one."""

    def _send(self, call: Call):
        raise NotImplementedError

    # ---- meta
    def health(self) -> dict:
        return self._send(Call("GET", "/health"))

    def version(self) -> dict:
        return self._send(Call("GET", "/v1/version"))

    def metrics(self) -> str:
        return self._send(Call("GET", "/metrics", parse=lambda response: response.text))

    def encoders(self) -> list[str]:
        return self._send(Call("GET", "/v1/encoders"))

    # ---- databases
    def create_database(self, name: str, encoder: str = DEFAULT_ENCODER, options: dict | None = None,
                        place_scans: bool = True) -> DatabaseInfo:
        """An empty database; it keeps a copy of each place's scan for registration unless `place_scans` is False."""
        return self._send(Call("POST", "/v1/databases", json={"name": name, "encoder": encoder,
                                                               "options": options or {}, "place_scans": place_scans},
                               parse=_model(DatabaseInfo)))

    def list_databases(self) -> list[DatabaseInfo]:
        return self._send(Call("GET", "/v1/databases", parse=_model(list[DatabaseInfo])))

    def get_database(self, name: str) -> DatabaseInfo:
        return self._send(Call("GET", f"/v1/databases/{name}", parse=_model(DatabaseInfo)))

    def delete_database(self, name: str) -> None:
        return self._send(Call("DELETE", f"/v1/databases/{name}", parse=lambda response: None))

    def trajectory(self, name: str) -> Trajectory:
        """Id, session, frame, time and world x, y of every place with a pose."""
        return self._send(Call("GET", f"/v1/databases/{name}/trajectory", parse=_model(Trajectory)))

    # ---- places
    def add_place(self, database: str, scan: ScanInput, session: str, frame: int, timestamp: float | None = None,
                  pose=None, format: str | None = None) -> PlacesAdded:
        content, format, _ = scan_body(scan, format)
        params = {"session": session, "frame": frame, "timestamp": timestamp, "format": format,
                  "pose": None if pose is None else ",".join(map(repr, _pose_values(pose)))}
        return self._send(Call("POST", f"/v1/databases/{database}/places", params=_present(params), content=content,
                               headers={"content-type": "application/octet-stream"}, parse=_model(PlacesAdded)))

    def add_places(self, database: str, scans: list[ScanInput], metadata: list[dict],
                   format: str | None = None) -> PlacesAdded:
        """A batch in one transaction: `metadata[i]` = {session, frame, timestamp?, pose?} of `scans[i]`."""
        files = []
        for scan in scans:
            content, _, name = scan_body(scan)
            files.append(("scans", (name, content, "application/octet-stream")))
        entries = [{**entry, "pose": _pose_values(entry.get("pose"))} for entry in metadata]
        return self._send(Call("POST", f"/v1/databases/{database}/places", params=_present({"format": format}),
                               files=files, data={"metadata": json.dumps(entries)}, parse=_model(PlacesAdded)))

    def get_place(self, database: str, place_id: int) -> PlaceInfo:
        return self._send(Call("GET", f"/v1/databases/{database}/places/{place_id}", parse=_model(PlaceInfo)))

    def delete_place(self, database: str, place_id: int) -> None:
        return self._send(Call("DELETE", f"/v1/databases/{database}/places/{place_id}",
                               parse=lambda response: None))

    # ---- query
    def query(self, database: str, scan: ScanInput, top_n: int | None = None, format: str | None = None,
              sessions: list[str] | None = None, time_range: tuple[float | None, float | None] | None = None,
              near: tuple[float, float] | None = None, radius: float | None = None,
              verify_top: int | None = None, earlier: list[ScanInput] = (),
              odometry: np.ndarray | None = None, times: list[float] | None = None,
              pose_method: str | None = None) -> QueryResult:
        """Top-N places; `verify_top` places registered for a pose, until one verifies (default: 3 where the
        database keeps place scans, else 0). `earlier`: scans of the same drive before this one (oldest first)
        for a pose model with a window, with `odometry`, the (K, 4, 4) poses of them and this scan last, in any
        one frame, and optionally their `times` (s, same order). `pose_method` ("apr-bica" or
        "scene-coordinates"): refused where the database's pose model is of another kind."""
        time_from, time_to = time_range or (None, None)
        near_x, near_y = near or (None, None)
        params = _present({"top_n": top_n, "session": sessions, "time_from": time_from, "time_to": time_to,
                           "near_x": near_x, "near_y": near_y, "radius": radius, "verify_top": verify_top,
                           "pose_method": pose_method})
        path = f"/v1/databases/{database}/query"
        if not len(earlier):
            content, format, _ = scan_body(scan, format)
            return self._send(Call("POST", path, params=_present({**params, "format": format}), content=content,
                                   headers={"content-type": "application/octet-stream"}, parse=_model(QueryResult)))
        files = []
        for part, value in [*(("earlier", e) for e in earlier), ("scan", scan)]:
            content, chosen, name = scan_body(value, format)
            files.append((part, (name, content, FORMAT_TYPES.get(chosen, "application/octet-stream"))))
        data = {name: json.dumps(np.asarray(value, float).tolist())
                for name, value in (("odometry", odometry), ("times", times)) if value is not None} or None
        return self._send(Call("POST", path, params=params, files=files, data=data, parse=_model(QueryResult)))

    # ---- jobs
    def submit_job(self, kind: str, **params: Any) -> Job:
        return self._send(Call("POST", "/v1/jobs", json={"kind": kind, "params": params}, parse=_model(Job)))

    def list_jobs(self) -> list[Job]:
        return self._send(Call("GET", "/v1/jobs", parse=_model(list[Job])))

    def get_job(self, job_id: str) -> Job:
        return self._send(Call("GET", f"/v1/jobs/{job_id}", parse=_model(Job)))

    def cancel_job(self, job_id: str) -> Job:
        return self._send(Call("DELETE", f"/v1/jobs/{job_id}", parse=_model(Job)))

    def list_artifacts(self, job_id: str) -> list[str]:
        return self._send(Call("GET", f"/v1/jobs/{job_id}/artifacts"))

    def get_artifact(self, job_id: str, name: str) -> bytes:
        return self._send(Call("GET", f"/v1/jobs/{job_id}/artifacts/{name}", parse=lambda response: response.content))


def _present(params: dict) -> dict:
    return {key: value for key, value in params.items() if value is not None}


class LidarplaceClient(_Endpoints):
    def __init__(self, base_url: str, api_key: str | None = None, timeout: float = 60.0,
                 transport: httpx.BaseTransport | None = None):
        headers = {"x-api-key": api_key} if api_key else {}
        self.http = httpx.Client(base_url=base_url, headers=headers, timeout=timeout, transport=transport)

    def _send(self, call: Call):
        response = self.http.request(call.method, call.path, params=call.params, json=call.json,
                                     content=call.content, files=call.files, data=call.data, headers=call.headers)
        return call.parse(_checked(response))

    def wait_job(self, job_id: str, timeout: float = 3600.0, poll: float = 0.5,
                 on_progress: Callable[[Job], None] | None = None) -> Job:
        """Poll until the job is final; `on_progress(job)` after each poll. TimeoutError past `timeout`."""
        deadline = time.monotonic() + timeout
        while True:
            job = self.get_job(job_id)
            if on_progress is not None:
                on_progress(job)
            if job.state in FINAL_STATES:
                return job
            if time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} is still {job.state} after {timeout} s")
            time.sleep(poll)

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> LidarplaceClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class AsyncLidarplaceClient(_Endpoints):
    def __init__(self, base_url: str, api_key: str | None = None, timeout: float = 60.0,
                 transport: httpx.AsyncBaseTransport | None = None):
        headers = {"x-api-key": api_key} if api_key else {}
        self.http = httpx.AsyncClient(base_url=base_url, headers=headers, timeout=timeout, transport=transport)

    async def _send(self, call: Call):
        response = await self.http.request(call.method, call.path, params=call.params, json=call.json,
                                           content=call.content, files=call.files, data=call.data,
                                           headers=call.headers)
        return call.parse(_checked(response))

    async def wait_job(self, job_id: str, timeout: float = 3600.0, poll: float = 0.5,
                       on_progress: Callable[[Job], None] | None = None) -> Job:
        deadline = time.monotonic() + timeout
        while True:
            job = await self.get_job(job_id)
            if on_progress is not None:
                on_progress(job)
            if job.state in FINAL_STATES:
                return job
            if time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} is still {job.state} after {timeout} s")
            await asyncio.sleep(poll)

    async def aclose(self) -> None:
        await self.http.aclose()

    async def __aenter__(self) -> AsyncLidarplaceClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()
