"""Every operation of the OpenAPI spec with malformed parameters and bodies: never a 5xx, never partial state.

Hand-picked awkward inputs beside the schemathesis run (test_service_schemathesis.py): values are drawn per
parameter type from a fixed pool, with a seed, so a failure repeats."""

from __future__ import annotations

import io
import random

import numpy as np
import pytest
from fastapi.testclient import TestClient
from test_service_support import street_scan, write_street

from lidarplace.service.app import create_app
from lidarplace.service.auth import create_api_key
from lidarplace.service.settings import Settings

AWKWARD_TEXT = ["", "k", "nope", "..", "../etc", "%2e%2e%2fx", "a" * 70, "ü", "1", "-1", "0", "1e309", "nan",
                "null", "[]", "{}", " ", "k/places", "\\x00"]
AWKWARD_NUMBERS = ["-1", "0", "1", "101", "1e309", "-inf", "nan", "abc", "", "2.5", "99999999999999999999"]


def npy(points: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, points)
    return buffer.getvalue()


BODIES = [b"", b"\x00" * 15, b"\x93NUMPY\x01\x00garbage", b"ply\nformat ascii 1.0\nend_header\n",
          b"VERSION 0.7\nFIELDS x y z\nPOINTS 5\nDATA binary\n", npy(np.zeros((3, 7), np.float32)),
          npy(street_scan(1, 500)), b"{", b'{"name": 1}', b"[]", b'{"kind": "build", "params": {"sequence": ".."}}',
          b'{"name": "z", "encoder": "scancontext", "options": {"rings": "many"}}', b'{"kind": "train", "params": []}',
          b'{"name": "k"}', b'{"name": "fresh"}',
          b'{"kind": "build", "params": {"sequence": "street", "database": "k"}}',
          b"\x00" * 300_000]
CONTENT_TYPES = [None, "application/json", "application/octet-stream", "application/x-npy", "multipart/form-data",
                 "text/plain", "application/x-pcd; charset=utf-8"]


def values_for(schema: dict) -> list[str]:
    kinds = {schema.get("type")} | {option.get("type") for option in schema.get("anyOf", [])}
    return AWKWARD_NUMBERS if kinds & {"integer", "number"} else AWKWARD_TEXT


@pytest.fixture()
def service(tmp_path):
    data = tmp_path / "var"
    key = create_api_key(data, "fuzz")
    write_street(data / "sequences" / "street", 3)
    settings = Settings(data=data, demo=False, max_body_bytes=200_000)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        client.headers["x-api-key"] = key
        assert client.post("/v1/databases", json={"name": "k"}).status_code == 201
        assert client.post("/v1/databases/k/places", params={"session": "s", "frame": 0},
                           content=npy(street_scan(0, 500))).status_code == 201
        client.data = data
        yield client


def test_no_operation_answers_5xx(service):
    spec = service.get("/openapi.json").json()
    rng = random.Random(7)
    problems, statuses = [], {}
    for path, operations in spec["paths"].items():
        for method, operation in operations.items():
            parameters = operation.get("parameters", [])
            for attempt in range(40 if method == "post" else 12):
                url = path
                params = {}
                for parameter in parameters:
                    choices = values_for(parameter.get("schema", {}))
                    if parameter["in"] == "path":
                        value = "k" if attempt % 3 == 0 else rng.choice(choices)
                        url = url.replace("{" + parameter["name"] + "}", value or "k")
                    elif rng.random() < 0.6:
                        params[parameter["name"]] = rng.choice(choices)
                headers = {}
                content_type = rng.choice(CONTENT_TYPES)
                if content_type:
                    headers["content-type"] = content_type
                if attempt % 4 == 3:
                    headers["x-api-key"] = rng.choice(["wrong", ""])
                body = BODIES[attempt % len(BODIES)] if method == "post" else None
                if body and body[:1] in (b"{", b"[") and rng.random() < 0.7:
                    headers["content-type"] = "application/json"
                response = service.request(method.upper(), url, params=params, content=body, headers=headers)
                statuses[response.status_code] = statuses.get(response.status_code, 0) + 1
                if response.status_code >= 500:
                    problems.append((method, url, params, content_type, body[:40] if body else body,
                                     response.status_code, response.text[:300]))
                elif response.status_code >= 400:
                    assert "error" in response.json() and response.json()["detail"], (url, response.text)
    assert not problems, "\n".join(map(str, problems[:10]))
    assert {200, 201, 204, 400, 401, 403, 404, 409, 413, 422} <= set(statuses), statuses  # reached every layer


def test_refused_requests_leave_nothing_behind(service):
    before = sorted(p.name for p in (service.data / "databases").iterdir())
    refused = [
        service.post("/v1/databases", json={"name": "new", "encoder": "nope"}),
        service.post("/v1/databases/k/places", params={"session": "s", "frame": 5}, content=b"\x93NUMPY bad"),
        service.post("/v1/databases/k/places", files=[("scans", ("a.npy", npy(street_scan(2, 500)))),
                                                      ("scans", ("b.npy", b"junk"))],
                     data={"metadata": '[{"session": "t", "frame": 1}, {"session": "t", "frame": 2}]'}),
        service.post("/v1/jobs", json={"kind": "build", "params": {"sequence": "../x", "database": "j"}}),
        service.post("/v1/databases/k/query", content=b"\x00" * 300_000),
    ]
    assert [r.status_code for r in refused] == [422, 400, 400, 403, 413]
    assert sorted(p.name for p in (service.data / "databases").iterdir()) == before
    info = service.get("/v1/databases/k").json()
    assert info["places"] == 1 and info["sessions"] == ["s"]
    assert service.get("/v1/jobs").json() == []
    folder = service.data / "databases" / "k"
    expected = {"manifest.json", "service.json", "places.sqlite", "places.sqlite-wal", "places.sqlite-shm",
                "writer.lock", "place_scans"}
    assert {p.name for p in folder.iterdir() if not p.name.startswith("vectors-g")} <= expected
    kept = folder / "place_scans"  # the copy of the one place stored, and nothing of the refused ones
    assert sorted(str(p.relative_to(kept)) for p in kept.rglob("*")) == ["manifest.json", "s", "s/000000.npz"]
