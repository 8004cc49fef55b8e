"""The HTTP API in-process (TestClient): databases, places, query, auth, limits, errors, jobs."""

from __future__ import annotations

import io
import json
import threading
import time

import numpy as np
import pytest
from conftest import TINY_SCR
from fastapi.testclient import TestClient
from test_service_support import street_scan, write_street

from lidarplace.index import PlaceDatabase
from lidarplace.localisation.place_scans import PlaceScans
from lidarplace.models.checkpoint import save_checkpoint
from lidarplace.models.encoder import get_encoder
from lidarplace.scans.io import read_scan, write_pcd
from lidarplace.scans.synthetic import simulate
from lidarplace.service.app import create_app
from lidarplace.service.auth import create_api_key, hash_key
from lidarplace.service.jobs.store import JOBS_DB, JobStore
from lidarplace.service.settings import Settings


def npy(points: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, points)
    return buffer.getvalue()


@pytest.fixture()
def service(tmp_path):
    key = create_api_key(tmp_path / "var", "tests")
    settings = Settings(data=tmp_path / "var", demo=False, max_points=130_000, max_body_bytes=2_500_000)
    with TestClient(create_app(settings), headers={"x-api-key": key}) as client:
        client.key = key
        client.data = tmp_path / "var"
        yield client


@pytest.fixture()
def filled(service, real_data):
    """Database `k` with the four KITTI 00 fixture scans, frames 94, 95, 198, 199, and no copies of them."""
    assert service.post("/v1/databases", json={"name": "k", "place_scans": False}).status_code == 201
    for frame in (94, 95, 198, 199):
        pose = ",".join(str(v) for v in [1, 0, 0, frame, 0, 1, 0, 0, 0, 0, 1, 0])
        params = {"session": "00", "frame": frame, "timestamp": frame * 0.1, "pose": pose}
        body = (real_data / f"kitti00/{frame:06d}.bin").read_bytes()
        response = service.post("/v1/databases/k/places", params=params, content=body,
                                headers={"content-type": "application/x-kitti-bin"})
        assert response.status_code == 201, response.text
    return service


def assert_error(response, status: int, kind: str, *words: str):
    assert response.status_code == status, response.text
    body = response.json()
    assert body["error"] == kind
    text = json.dumps(body["detail"])
    for word in words:
        assert word in text, (word, text)


def test_databases_lifecycle(service):
    created = service.post("/v1/databases", json={"name": "a", "encoder": "scancontext", "options": {"rings": 10}})
    assert created.status_code == 201
    info = created.json()
    assert info["places"] == 0 and info["encoder"]["config"]["rings"] == 10 and info["encoder"]["dim"] == 10
    assert info["index_type"] == "flat" and info["size_bytes"] > 0
    assert [d["name"] for d in service.get("/v1/databases").json()] == ["a"]
    assert service.get("/v1/databases/a").json()["encoder"]["config_hash"] == info["encoder"]["config_hash"]
    assert_error(service.post("/v1/databases", json={"name": "a"}), 409, "conflict", "exists already")
    assert service.delete("/v1/databases/a").status_code == 204
    assert_error(service.get("/v1/databases/a"), 404, "not_found", "'a'")
    assert service.get("/v1/databases").json() == []
    assert not any(service.data.joinpath("databases").iterdir())  # nothing left behind
    assert "scancontext" in service.get("/v1/encoders").json()


def test_create_refusals_leave_nothing(service):
    assert_error(service.post("/v1/databases", json={"name": "../x"}), 422, "invalid_request", "body.name")
    assert_error(service.post("/v1/databases", json={"name": "b", "encoder": "nope"}), 422, "invalid_request",
                 "unknown encoder", "scancontext")
    assert_error(service.post("/v1/databases", json={"name": "b", "options": {"rings": -1}}), 422,
                 "invalid_request", "rings")
    assert_error(service.post("/v1/databases", content=b"{", headers={"content-type": "application/json"}), 422,
                 "invalid_request")
    assert service.get("/v1/databases").json() == []
    assert not service.data.joinpath("databases", "b").exists()


def test_query_returns_the_scan_itself_first_with_pose_and_timings(filled, real_data):
    body = (real_data / "kitti00/000198.bin").read_bytes()
    result = filled.post("/v1/databases/k/query", content=body, params={"top_n": 3},
                         headers={"content-type": "application/octet-stream"}).json()
    assert [m["rank"] for m in result["matches"]] == [1, 2, 3]
    best = result["matches"][0]
    # the distance of a scan to itself is 0 up to the float32 rounding of the FFT correlation
    assert best["frame"] == 198 and best["distance"] < 1e-5 and abs(best["yaw_deg"]) < 1e-6
    assert best["pose"][0][3] == 198 and best["timestamp"] == pytest.approx(19.8)
    assert result["matches"][1]["frame"] == 199  # the next frame, 1 m on
    assert set(result["timings_ms"]) == {"decode", "encode", "search", "verify", "total"}
    assert result["points"] > 100_000 or result["points"] == pytest.approx(len(body) / 16, rel=0.01)
    assert result["pose_estimates"] == {"best": None, "apr": None, "verified": None}  # no place scans, no pose model
    assert result["preview"] is None


def test_a_query_can_ask_for_a_preview_of_its_points(filled, real_data):
    body = (real_data / "kitti00/000198.bin").read_bytes()
    points = np.fromfile(real_data / "kitti00/000198.bin", np.float32).reshape(-1, 4)
    preview = filled.post("/v1/databases/k/query", content=npy(points[:, :3]), params={"preview": 1000}).json()
    assert 900 <= len(preview["preview"]) <= 1000 and all(len(xy) == 2 for xy in preview["preview"])
    assert preview["preview"][1] == pytest.approx(points[len(points) // 1000 + 1, :2], abs=0.01)  # evenly drawn
    assert_error(filled.post("/v1/databases/k/query", content=body, params={"preview": 20_001}), 422,
                 "invalid_request", "preview")


def test_query_filters(filled, real_data):
    body = (real_data / "kitti00/000198.bin").read_bytes()

    def frames(**params):
        response = filled.post("/v1/databases/k/query", content=body, params=params)
        assert response.status_code == 200, response.text
        return [m["frame"] for m in response.json()["matches"]]

    assert sorted(frames()) == [94, 95, 198, 199]
    assert sorted(frames(time_from=9.45, time_to=19.85)) == [95, 198]
    assert sorted(frames(near_x=94.5, near_y=0, radius=1)) == [94, 95]
    assert frames(session="other") == []
    assert_error(filled.post("/v1/databases/k/query", content=body, params={"near_x": 1, "radius": 2}), 422,
                 "invalid_request", "near_x, near_y and radius")
    assert_error(filled.post("/v1/databases/k/query", content=body, params={"time_from": 5, "time_to": 1}), 422,
                 "invalid_request", "after")
    assert_error(filled.post("/v1/databases/k/query", content=body, params={"top_n": 101}), 422,
                 "invalid_request", "at most 100")
    assert_error(filled.post("/v1/databases/k/query", content=body, params={"radius": -1}), 422, "invalid_request",
                 "query.radius")


def test_scan_formats_by_content_type_and_parameter(filled, real_data, tmp_path):
    points = np.fromfile(real_data / "kitti00/000095.bin", dtype=np.float32).reshape(-1, 4)
    write_pcd(tmp_path / "s.pcd", points)
    bodies = {"application/x-npy": npy(points), "application/x-pcd": (tmp_path / "s.pcd").read_bytes(),
              "application/octet-stream": npy(points)}
    for content_type, body in bodies.items():
        response = filled.post("/v1/databases/k/query", content=body, headers={"content-type": content_type})
        assert response.json()["matches"][0]["frame"] == 95, content_type
    response = filled.post("/v1/databases/k/query", content=npy(points), params={"format": "npy"},
                           headers={"content-type": "text/plain"})
    assert response.json()["matches"][0]["frame"] == 95


def test_malformed_scans_are_400_with_the_problem(filled, real_data):
    whole = (real_data / "kitti00/000094.bin").read_bytes()
    cases = [
        (whole[:100001], {}, "application/x-kitti-bin", "16-byte"),
        (b"", {}, "application/octet-stream", "empty"),
        (b"VERSION 0.7\nFIELDS x y z\n", {}, "application/x-pcd", "pcd"),
        (npy(np.zeros((5, 2), np.float32)), {}, "application/x-npy", "(5, 2)"),
        (npy(np.full((5, 3), np.nan, np.float32)), {}, "application/x-npy", "finite"),
        (whole, {"format": "lasfile"}, "application/octet-stream", "unknown scan format"),
        (whole, {}, "image/png", "content type"),
    ]
    for body, params, content_type, word in cases:
        response = filled.post("/v1/databases/k/query", content=body, params=params,
                               headers={"content-type": content_type})
        assert_error(response, 400, "malformed_scan", word)


def test_limits_413_points_and_body(service, real_data):
    service.post("/v1/databases", json={"name": "k"})
    too_many = npy(street_scan(0, 140_000))
    assert_error(service.post("/v1/databases/k/query", content=too_many), 413, "too_large", "140000 points",
                 "130000")
    body = (real_data / "kitti00/000094.bin").read_bytes()  # 1.9 MB; twice that is over the 2.5 MB limit
    assert_error(service.post("/v1/databases/k/query", content=body + body), 413, "too_large", "2500000 bytes")

    def chunks():  # no Content-Length: the limit is enforced while the body streams in
        for _ in range(10):
            yield b"\0" * 500_000

    assert_error(service.post("/v1/databases/k/query", content=chunks()), 413, "too_large", "passed 2500000")
    assert service.get("/v1/databases/k").json()["places"] == 0


def test_unknown_database_is_404(service, real_data):
    body = (real_data / "kitti00/000094.bin").read_bytes()
    assert_error(service.post("/v1/databases/nope/query", content=body), 404, "not_found", "'nope'")
    assert_error(service.post("/v1/databases/nope/places", params={"session": "s", "frame": 0}, content=body), 404,
                 "not_found")
    assert_error(service.get("/v1/databases/nope/places/1"), 404, "not_found")
    assert_error(service.delete("/v1/databases/nope"), 404, "not_found")
    assert_error(service.get("/v1/no/such/route"), 404, "not_found")


def test_places_get_delete_duplicates(filled, real_data):
    place = filled.get("/v1/databases/k/places/1").json()
    assert place["frame"] == 94 and place["session"] == "00" and place["pose"][0][3] == 94
    body = (real_data / "kitti00/000094.bin").read_bytes()
    assert_error(filled.post("/v1/databases/k/places", params={"session": "00", "frame": 94}, content=body), 422,
                 "invalid_request", "stored already")
    assert_error(filled.post("/v1/databases/k/places", content=body), 422, "invalid_request", "session and frame")
    assert_error(filled.post("/v1/databases/k/places", params={"session": "n", "frame": 1, "pose": "1,2,3"},
                             content=body), 422, "invalid_request", "12 (3x4) or 16")
    assert filled.delete("/v1/databases/k/places/1").status_code == 204
    assert_error(filled.get("/v1/databases/k/places/1"), 404, "not_found", "id 1")
    assert_error(filled.delete("/v1/databases/k/places/1"), 404, "not_found", "id 1")
    assert filled.get("/v1/databases/k").json()["places"] == 3


def test_multipart_batch_is_all_or_nothing(service):
    service.post("/v1/databases", json={"name": "m"})
    scans = [("scans", (f"{i}.npy", npy(street_scan(i)), "application/x-npy")) for i in range(3)]
    metadata = [{"session": "s", "frame": i, "timestamp": i * 0.5, "pose": np.eye(4).ravel().tolist()}
                for i in range(3)]
    response = service.post("/v1/databases/m/places", files=scans, data={"metadata": json.dumps(metadata)})
    assert response.status_code == 201, response.text
    assert response.json()["ids"] == [1, 2, 3]
    bad = scans[:2] + [("scans", ("bad.npy", b"\x93NUMPY garbage", "application/x-npy"))]
    batch = [{"session": "t", "frame": i} for i in range(3)]
    assert_error(service.post("/v1/databases/m/places", files=bad, data={"metadata": json.dumps(batch)}), 400,
                 "malformed_scan", "bad.npy")
    assert_error(service.post("/v1/databases/m/places", files=scans, data={"metadata": json.dumps(batch[:2])}), 422,
                 "invalid_request", "3 scans but 2")
    assert_error(service.post("/v1/databases/m/places", files=scans, data={"metadata": "[{\"frame\": 1}]"}), 422,
                 "invalid_request", "session")
    assert service.get("/v1/databases/m").json()["places"] == 3  # none of the refused batches stored anything


def test_api_keys(tmp_path, real_data):
    data = tmp_path / "var"
    key = create_api_key(data, "writer")
    stored = (data / "api_keys.json").read_text()
    assert key not in stored and hash_key(key) in stored  # only the digest is kept
    other = "lp_from_the_environment"
    settings = Settings(data=data, demo=False, api_key_hashes=[hash_key(other)])
    with TestClient(create_app(settings)) as client:
        assert_error(client.post("/v1/databases", json={"name": "a"}), 401, "unauthenticated", "X-API-Key")
        assert_error(client.post("/v1/databases", json={"name": "a"}, headers={"x-api-key": "wrong"}), 403,
                     "forbidden", "not valid")
        assert client.post("/v1/databases", json={"name": "a"}, headers={"x-api-key": key}).status_code == 201
        assert client.post("/v1/databases", json={"name": "b"},
                           headers={"authorization": f"Bearer {other}"}).status_code == 201
        assert client.get("/v1/databases").status_code == 200  # reads are open by default
        assert_error(client.delete("/v1/databases/a"), 401, "unauthenticated")
        assert_error(client.post("/v1/jobs", json={"kind": "build", "params": {}}), 401, "unauthenticated")
    with TestClient(create_app(Settings(data=data, demo=False, read_auth=True))) as client:
        assert_error(client.get("/v1/databases"), 401, "unauthenticated")
        assert_error(client.get("/v1/databases", headers={"x-api-key": "nope"}), 403, "forbidden")
        assert client.get("/v1/databases", headers={"x-api-key": key}).status_code == 200
        assert client.get("/health").status_code == 200


def test_no_keys_configured_refuses_writes_and_says_how(tmp_path):
    with TestClient(create_app(Settings(data=tmp_path, demo=False))) as client:
        assert_error(client.post("/v1/databases", json={"name": "a"}), 401, "unauthenticated",
                     "lidarplace apikey create")


def test_cors_is_off_by_default_and_configurable(tmp_path):
    preflight = {"origin": "https://example.org", "access-control-request-method": "POST"}
    with TestClient(create_app(Settings(data=tmp_path, demo=False))) as client:
        response = client.options("/v1/databases", headers=preflight)
        assert "access-control-allow-origin" not in response.headers
    settings = Settings(data=tmp_path, demo=False, cors_origins=["https://example.org"])
    with TestClient(create_app(settings)) as client:
        response = client.options("/v1/databases", headers=preflight)
        assert response.headers["access-control-allow-origin"] == "https://example.org"


def test_encoder_mismatch_is_409(service, real_data):
    identity = get_encoder("scancontext").identity | {"config_hash": "0" * 64}  # weights this service lacks
    PlaceDatabase.create(service.data / "databases/k", identity).close()
    body = (real_data / "kitti00/000094.bin").read_bytes()
    assert_error(service.post("/v1/databases/k/query", content=body), 409, "conflict", "config hash 000000000000")
    sequence = write_street(service.data / "sequences/s", 3)
    response = service.post("/v1/jobs", json={"kind": "build", "params": {"sequence": str(sequence),
                                                                          "database": "k"}})
    assert_error(response, 409, "conflict", "rebuild the database")
    response = service.post("/v1/jobs", json={"kind": "build", "params": {"sequence": str(sequence), "database": "k",
                                                                          "encoder": "scancontext"}})
    assert_error(response, 409, "conflict", "leave encoder out")


def test_job_paths_are_confined_to_the_roots(service, tmp_path):
    roots = service.data / "sequences"
    write_street(roots / "inside", 3)
    outside = write_street(tmp_path / "outside", 3)
    (roots / "link").symlink_to(outside)

    def submit(path):
        return service.post("/v1/jobs", json={"kind": "build", "params": {"sequence": path, "database": "x"}})

    assert_error(submit("../outside"), 403, "forbidden", "'..'")
    assert_error(submit("inside/../../outside"), 403, "forbidden", "'..'")
    assert_error(submit(str(outside)), 403, "forbidden", "outside the job roots")
    assert_error(submit("link"), 403, "forbidden", "outside the job roots")
    assert_error(submit("missing"), 422, "invalid_request", "no such")
    assert_error(service.post("/v1/jobs", json={"kind": "fly", "params": {}}), 422, "invalid_request", "body.kind")
    assert_error(service.post("/v1/jobs", json={"kind": "train", "params": {}}), 422, "invalid_request", "encoder")
    assert_error(service.post("/v1/jobs", json={"kind": "build", "params": {"sequence": "inside"}}), 422,
                 "invalid_request", "database")
    assert service.get("/v1/jobs").json() == []
    assert submit("inside").status_code == 201


def wait_for(client, job_id: str, timeout: float = 90.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["state"] not in ("queued", "running"):
            return job
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} still {job['state']} after {timeout} s")


def test_failed_job_reports_why(service):
    write_street(service.data / "sequences/street", 3)
    params = {"protocol": "pnv", "sequence": "street"}
    job = service.post("/v1/jobs", json={"kind": "evaluate", "params": params}).json()
    done = wait_for(service, job["id"])
    assert done["state"] == "failed" and "across-sessions" in done["error"]


def test_a_build_job_without_rerank_makes_a_cosine_database_and_keeps_it(service):
    write_street(service.data / "sequences/street", 3)
    params = {"sequence": "street", "database": "c", "encoder": "scancontext", "rerank": False}
    job = service.post("/v1/jobs", json={"kind": "build", "params": params}).json()
    assert wait_for(service, job["id"])["state"] == "succeeded"
    assert json.loads((service.data / "databases/c/manifest.json").read_text())["rerank"] is False
    again = service.post("/v1/jobs", json={"kind": "build", "params": params | {"rerank": True}}).json()
    done = wait_for(service, again["id"])
    assert done["state"] == "failed" and "ranks its queries by cosine alone" in done["error"]


def test_a_build_job_keeps_place_scans_and_its_queries_rank_by_the_verified_pose(service):
    street = write_street(service.data / "sequences/street", 4)
    params = {"sequence": "street", "database": "p", "encoder": "scancontext"}  # keeps place scans by default
    job = service.post("/v1/jobs", json={"kind": "build", "params": params}).json()
    done = wait_for(service, job["id"])
    assert done["state"] == "succeeded" and done["result"]["place_scans_kept"] == 4, done
    assert all(PlaceScans(service.data / "databases/p").has("street", frame) for frame in range(4))
    body = (street / "velodyne" / "000002.bin").read_bytes()
    result = service.post("/v1/databases/p/query", content=body, params={"top_n": 3}).json()
    assert result["ranked_by"] == "pose" and result["matches"][0]["frame"] == 2
    assert result["pose_estimates"]["verified"]["reference_id"] == result["matches"][0]["id"]


def test_a_train_job_fine_tunes_the_bundled_weights(service):
    write_street(service.data / "sequences/street", 4, period=20.0)  # revisits 30 s apart can be validated
    params = {"encoder": "bspr", "sequences": ["street"], "init": "bundled", "epochs": 1, "steps_per_epoch": 1,
              "batch_size": 4, "negative_radius": 4.0, "coarse_weight": 0.0, "learning_rate": 1e-4}
    job = service.post("/v1/jobs", json={"kind": "train", "params": params}).json()
    done = wait_for(service, job["id"], timeout=180)
    assert done["state"] == "succeeded", done["error"]
    config = json.loads(service.get(f"/v1/jobs/{job['id']}/artifacts/checkpoint/config.json").content)
    assert config["training"]["config"]["init"].endswith("weights/bspr")
    assert config["training"]["config"]["negative_radius"] == 4.0 and config["config"]["network"]["dim"] == 256
    refused = service.post("/v1/jobs", json={"kind": "train", "params": params | {"init": "/etc"}})
    assert_error(refused, 403, "forbidden", "outside the job roots")


def test_an_adapt_job_refuses_a_drive_without_revisits_and_says_how_many(service):
    simulate("campus", 3, 1, 20, "vlp16", service.data / "sequences/short", progress=False)  # no revisit
    refused = service.post("/v1/jobs", json={"kind": "adapt", "params": {"sequences": ["short/00"],
                                                                         "config": {"epochs": 0, "fly": 1}}})
    assert_error(refused, 422, "invalid_request", "config of an adapt job", "epochs", "fly")
    assert_error(service.post("/v1/jobs", json={"kind": "adapt", "params": {"sequences": []}}), 422,
                 "invalid_request", "sequences")
    needs = {"min_check_revisits": 8, "min_train_revisits": 1}
    params = {"sequences": ["short/00"], "config": needs}
    job = service.post("/v1/jobs", json={"kind": "adapt", "params": params}).json()
    done = wait_for(service, job["id"])
    assert done["state"] == "failed" and done["error"].startswith("AdaptError:"), done
    assert "too few revisit queries" in done["error"] and "0 at 30 s" in done["error"] and "at least 9" in done["error"]
    for name, status, words in ((f"job:{job['id']}", 409, ("adapt job is failed", "too few")),
                                ("job:nope", 422, ("adapt or train job",))):
        refused = service.post("/v1/databases", json={"name": "a", "encoder": "bspr", "options": {"checkpoint": name}})
        assert_error(refused, status, "conflict" if status == 409 else "invalid_request", *words)
    assert not (service.data / "databases/a").exists()


def test_a_checkpoint_named_job_id_is_the_adapt_jobs_adapted_weights(service):
    tiny = get_encoder("bspr", weights="random", dim=32, bev_width=16, point_width=16, clusters=4, voxel_width=8,
                       heads=2, preprocess={"points": 256, "max_voxels": 2048})
    folder = service.data / "jobs/done/adapted/best"
    save_checkpoint(folder, "bspr", {"preprocess": tiny.preprocess, "network": tiny.config["network"]},
                    tiny.network.state_dict())
    store = JobStore(service.data / JOBS_DB)
    won, kept = (store.create("adapt", {"sequences": ["drive"], "config": {}}) for _ in range(2))
    store.finish(won["id"], "succeeded", result={"checkpoint": str(folder), "adapted_weights": str(folder)})
    store.finish(kept["id"], "succeeded", result={"checkpoint": None, "adapted_weights": str(folder),
                                                  "build_job": {"options": {"fov_deg": 70.4}}})
    refused = service.post("/v1/databases", json={"name": "a", "options": {"checkpoint": f"job:{kept['id']}"}})
    assert_error(refused, 409, "conflict", "kept the bundled weights", "'fov_deg': 70.4", str(folder))
    created = service.post("/v1/databases", json={"name": "a", "options": {"checkpoint": f"job:{won['id']}"}})
    assert created.status_code == 201, created.text
    assert created.json()["encoder"]["checkpoint"] == str(folder.resolve()) and created.json()["encoder"]["dim"] == 32
    sidecar = json.loads((service.data / "databases/a/service.json").read_text())
    assert sidecar["options"] == {"checkpoint": str(folder.resolve())}  # the folder, not the name, is kept


def test_cancel_a_queued_job(service):
    write_street(service.data / "sequences/street", 3)
    first = service.post("/v1/jobs", json={"kind": "build", "params": {"sequence": "street", "database": "a"}})
    second = service.post("/v1/jobs", json={"kind": "build", "params": {"sequence": "street", "database": "a"}})
    cancelled = service.delete(f"/v1/jobs/{second.json()['id']}").json()  # waits: one writer per database
    assert cancelled["state"] == "cancelled"
    assert wait_for(service, first.json()["id"])["state"] == "succeeded"
    assert service.get(f"/v1/jobs/{second.json()['id']}").json()["state"] == "cancelled"
    assert_error(service.delete(f"/v1/jobs/{second.json()['id']}"), 409, "conflict", "cancelled already")
    assert_error(service.get("/v1/jobs/nope"), 404, "not_found", "'nope'")
    assert_error(service.get("/v1/jobs/nope/artifacts"), 404, "not_found", "'nope'")


def test_metrics(filled, real_data):
    filled.post("/v1/databases/k/query", content=(real_data / "kitti00/000094.bin").read_bytes())
    text = filled.get("/metrics").text
    assert 'lidarplace_requests_total{method="POST",route="/v1/databases/{name}/query",status="200"} 1.0' in text
    assert 'lidarplace_request_seconds_count{method="POST",route="/v1/databases/{name}/query"} 1.0' in text
    assert 'lidarplace_database_places{database="k"} 4.0' in text
    assert "lidarplace_job_queue_depth 0.0" in text


def key_paths(value, path=""):
    """Every key path of a JSON value (list items under [i])."""
    if isinstance(value, dict):
        return {path} | {p for key, item in value.items() for p in key_paths(item, f"{path}.{key}")}
    if isinstance(value, list):
        return {path} | {p for i, item in enumerate(value) for p in key_paths(item, f"{path}[{i}]")}
    return {path}


def test_lidarplace_locate_prints_the_answer_the_service_sends(filled, real_data):
    from typer.testing import CliRunner

    from lidarplace.clients.cli import app

    kept = PlaceScans(filled.data / "databases/k")
    for frame in (94, 95, 198, 199):  # copies for registration, as a database built with the defaults keeps
        kept.save("00", frame, read_scan(real_data / f"kitti00/{frame:06d}.bin").xyz)
    scan = real_data / "kitti00/000095.bin"
    sent = filled.post("/v1/databases/k/query", content=scan.read_bytes()).json()
    printed = CliRunner().invoke(app, ["locate", str(scan), "--db", str(filled.data / "databases/k")])
    assert printed.exit_code == 0, printed.output
    answer = json.loads(printed.stdout)
    assert key_paths(answer) == key_paths(sent)
    assert sent["pose_estimates"]["verified"] is not None
    assert [m["id"] for m in answer["matches"]] == [m["id"] for m in sent["matches"]]
    assert np.allclose(answer["pose_estimates"]["verified"]["pose"], sent["pose_estimates"]["verified"]["pose"])


def test_verified_pose_where_the_database_keeps_place_scans(service, real_data):
    """KITTI 08 frames 720 and 1500: the same place ~149 degrees of yaw and ~2.3 m apart."""
    service.post("/v1/databases", json={"name": "v"})  # keeps place scans by default
    pair = real_data / "kitti08_pair"
    first, second = sorted(pair.glob("*.bin"))
    response = service.post("/v1/databases/v/places", params={"session": "08", "frame": 720,
                                                              "pose": "1,0,0,10,0,1,0,20,0,0,1,0"},
                            content=first.read_bytes(), headers={"content-type": "application/x-kitti-bin"})
    assert response.status_code == 201, response.text
    assert PlaceScans(service.data / "databases/v").has("08", 720)  # kept for registration
    result = service.post("/v1/databases/v/query", content=second.read_bytes(), params={"top_n": 1}).json()
    verified = result["pose_estimates"]["verified"]
    assert verified is not None and verified["reference_id"] == result["matches"][0]["id"]
    world_T_query = np.asarray(verified["pose"])
    yaw = np.degrees(np.arctan2(world_T_query[1, 0], world_T_query[0, 0]))
    assert abs(abs(yaw) - 149) < 5
    assert 1.0 < np.hypot(world_T_query[0, 3] - 10, world_T_query[1, 3] - 20) < 4.0
    assert result["matches"][0]["verification"]["verified"] and result["timings_ms"]["verify"] > 0
    assert result["ranked_by"] == "pose"
    best = result["pose_estimates"]["best"]  # the verified pose, with the default model's probability
    assert best["source"] == "verified" and best["pose"] == verified["pose"] and best["calibrated"]
    assert best["reference_id"] == verified["reference_id"] and best["method"] == \
        "registration, the default confidence model"
    assert 0.9 <= best["confidence"] <= 1 and verified["method"] == "registration, uncalibrated fitness and peak"
    skipped = service.post("/v1/databases/v/query", content=second.read_bytes(), params={"verify_top": 0}).json()
    assert skipped["pose_estimates"]["verified"] is None and skipped["timings_ms"]["verify"] == 0
    assert skipped["pose_estimates"]["best"] is None  # nothing registered and no pose model
    assert skipped["ranked_by"] == "descriptor"


def test_verifying_without_place_scans_is_409(filled, real_data):
    body = (real_data / "kitti00/000094.bin").read_bytes()
    assert filled.post("/v1/databases/k/query", content=body).json()["pose_estimates"]["verified"] is None
    assert_error(filled.post("/v1/databases/k/query", content=body, params={"verify_top": 1}), 409, "conflict",
                 "no stored scan copy", "verify_top=0")


def test_learned_encoder_database_needs_no_service_change(service, tmp_path):
    tiny = {"weights": "random", "dim": 32, "bev_width": 16, "point_width": 16, "clusters": 4, "voxel_width": 8,
            "heads": 2, "preprocess": {"points": 256, "max_voxels": 2048}}
    created = service.post("/v1/databases", json={"name": "learned", "encoder": "bspr", "options": tiny})
    assert created.status_code == 201, created.text
    assert created.json()["encoder"]["dim"] == 32
    for frame in range(3):
        response = service.post("/v1/databases/learned/places", params={"session": "s", "frame": frame},
                                content=npy(street_scan(frame)))
        assert response.status_code == 201, response.text
    result = service.post("/v1/databases/learned/query", content=npy(street_scan(1))).json()
    assert result["matches"][0]["frame"] == 1 and result["matches"][0]["score"] == pytest.approx(1, abs=1e-5)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    refused = service.post("/v1/databases", json={"name": "ck", "encoder": "bspr",
                                                  "options": {"checkpoint": str(outside)}})
    assert_error(refused, 403, "forbidden", "checkpoint", "outside the job roots")
    assert not (service.data / "databases/ck").exists()


def test_apr_pose_where_the_database_carries_a_pose_model(filled, real_data, tmp_path):
    from lidarplace.models.pose_models import DATABASE_FOLDER, attach_to_database
    from lidarplace.models.scene_coordinates import ScrConfig
    from lidarplace.scans.io import read_scan
    from lidarplace.scans.sequence import write_sequence
    from lidarplace.service.databases import POSE_MODEL_FOLDER
    from lidarplace.training.scene_coordinates import ScrTrainingConfig, train_scene_coordinates

    body = (real_data / "kitti00/000094.bin").read_bytes()
    assert filled.post("/v1/databases/k/query", content=body).json()["pose_estimates"]["apr"] is None
    assert_error(filled.post("/v1/databases/k/query", files=[("earlier", ("a.bin", body[:16])), ("scan", ("q", body))],
                             data={"odometry": json.dumps([list(np.eye(4)[:3].ravel())] * 2)}),
                 422, "invalid_request", "has no pose model")
    assert_error(filled.post("/v1/databases/k/query", content=body, params={"pose_method": "scene-coordinates"}),
                 409, "conflict", "asks for pose method scene-coordinates, but the database has no pose model")
    frames = [94, 95, 198, 199]
    poses = np.repeat(np.eye(4)[None], 4, axis=0)
    poses[:, 0, 3] = frames
    write_sequence(tmp_path / "map", [read_scan(real_data / f"kitti00/{f:06d}.bin").points for f in frames], poses,
                   np.arange(4) * 0.1)
    train_scene_coordinates([tmp_path / "map"], tmp_path / "scr", ScrTrainingConfig(
        epochs=1, batch_size=2, views=1, cells_per_scan=8, model=ScrConfig.from_dict(TINY_SCR)),
        cache_dir=tmp_path / "cache")
    attach_to_database(tmp_path / "scr", filled.data / "databases" / "k")
    result = filled.post("/v1/databases/k/query", content=body).json()
    apr = result["pose_estimates"]["apr"]
    assert apr is not None and 0 < apr["confidence"] <= 1
    assert apr["method"] == "scene-coordinates, uncalibrated"  # no validation session
    narrow = read_scan(real_data / "kitti00/000094.bin").points
    narrow = narrow[np.abs(np.arctan2(narrow[:, 1], narrow[:, 0])) < np.radians(30)]  # a 60-degree field of view
    refused = filled.post("/v1/databases/k/query", content=narrow.tobytes())
    assert_error(refused, 400, "malformed_scan", "pose model's sensor (hdl64)", "azimuth")
    assert np.allclose(np.asarray(apr["pose"])[:3, :3] @ np.asarray(apr["pose"])[:3, :3].T, np.eye(3), atol=1e-5)
    assert result["timings_ms"]["apr"] > 0 and result["pose_estimates"]["verified"] is None
    best = result["pose_estimates"]["best"]  # nothing verified: the map-free pose, its score no probability
    assert best == {"pose": apr["pose"], "source": "apr", "confidence": apr["confidence"], "calibrated": False,
                    "method": apr["method"], "reference_id": None}
    assert POSE_MODEL_FOLDER == DATABASE_FOLDER

    # a window: the query scan with earlier scans of the drive and the odometry of all three (fewer points each,
    # to stay within the test's body limit)
    earlier = [read_scan(real_data / f"kitti00/{f:06d}.bin").points[::4].tobytes() for f in (95, 198)]
    query = read_scan(real_data / "kitti00/000094.bin").points[::2].tobytes()
    odometry = [list(np.eye(4)[:3].ravel() + [0, 0, 0, x, 0, 0, 0, 0, 0, 0, 0, 0]) for x in (-30.0, -15.0, 0.0)]
    files = [("earlier", ("a.bin", earlier[0])), ("earlier", ("b.bin", earlier[1])), ("scan", ("q.bin", query))]
    windowed = filled.post("/v1/databases/k/query", files=files, data={"odometry": json.dumps(odometry)})
    assert windowed.status_code == 200, windowed.text
    window_apr = windowed.json()["pose_estimates"]["apr"]
    assert window_apr["method"] == "scene-coordinates, window of 3 scans, uncalibrated"
    alone = filled.post("/v1/databases/k/query", files=[("scan", ("q.bin", query))]).json()
    assert alone["matches"] == windowed.json()["matches"]  # the places are the query scan's
    assert alone["pose_estimates"]["apr"] == filled.post("/v1/databases/k/query", content=query).json()[
        "pose_estimates"]["apr"] != window_apr
    in_order = {"odometry": json.dumps(odometry), "times": "[10.0, 11.5, 13.0]"}
    assert filled.post("/v1/databases/k/query", files=files, data=in_order).json()["pose_estimates"]["apr"] == \
        window_apr
    for wrong, expected in (({}, "need their poses"), ({"odometry": json.dumps(odometry[:2])}, "3 poses"),
                            ({"odometry": "[[1, 2]"}, "JSON list"),
                            ({"odometry": json.dumps([[2.0] + row[1:] for row in odometry])}, "not orthonormal"),
                            ({"odometry": json.dumps(odometry), "heading": "1"}, "unknown parts"),
                            ({**in_order, "times": "[11.5, 10.0, 13.0]"},
                             "out of time order: scan 2 at 10.000000 s is not after scan 1 at 11.500000 s"),
                            ({**in_order, "times": "[10.0, 13.0, 13.0]"}, "scan 3 at 13.000000 s is not after"),
                            ({**in_order, "times": "[10.0, 13.0]"}, "one finite time per scan of the window (3"),
                            ({**in_order, "times": "[10.0, null, 13.0]"}, "one finite time per scan"),
                            ({**in_order, "times": "ten"}, "times: "),):
        assert_error(filled.post("/v1/databases/k/query", files=files, data=wrong), 422, "invalid_request", expected)
    assert_error(filled.post("/v1/databases/k/query", files=files[2:], data={"times": "[1.0]"}),
                 422, "invalid_request", "with the query scan alone, send none")
    wide = read_scan(real_data / "kitti00/000095.bin").points
    narrow_earlier = wide[np.abs(np.arctan2(wide[:, 1], wide[:, 0])) < np.radians(30)][::2].tobytes()
    assert_error(filled.post("/v1/databases/k/query", files=[("earlier", ("a.bin", narrow_earlier)), *files[1:]],
                             data=in_order),  # another sensor's field of view among the window's scans
                 400, "malformed_scan", "scan 1 of 3 does not look like one of the pose model's sensor (hdl64)")
    assert filled.post("/v1/databases/k/query", content=body, params={"pose_method": "scene-coordinates"}
                       ).status_code == 200
    assert_error(filled.post("/v1/databases/k/query", content=body, params={"pose_method": "apr-bica"}),
                 409, "conflict", "asks for pose method apr-bica, but the database's pose model is scene-coordinates")
    assert_error(filled.post("/v1/databases/k/query", content=body, params={"pose_method": "icp"}),
                 422, "invalid_request", "pose_method")
    too_many = [("earlier", (f"{i}.bin", earlier[0][:16])) for i in range(5)] + [("scan", ("q.bin", query))]
    assert_error(filled.post("/v1/databases/k/query", files=too_many, data={"odometry": json.dumps(odometry * 2)}),
                 422, "invalid_request", "takes at most 5")
    assert_error(filled.post("/v1/databases/k/query", files=files[:2], data={"odometry": json.dumps(odometry[:2])}),
                 400, "malformed_scan", "one file part named 'scan'")
    assert_error(filled.post("/v1/databases/k/query", files=[("earlier", (f"{i}.bin", b"x")) for i in range(17)]),
                 400, "malformed_scan", "unreadable multipart body", "at most 16 scans")
    assert_error(filled.post("/v1/databases/k/query", files=[("earlier", ("a.bin", b"")), files[2]],
                             data={"odometry": json.dumps(odometry[1:])}),
                 400, "malformed_scan", "earlier a.bin: empty")

    (filled.data / "databases/k/.pose_model.new").mkdir()  # left by an attachment that a crash interrupted
    replacing = threading.Thread(target=lambda: [attach_to_database(tmp_path / "scr", filled.data / "databases/k")
                                                 for _ in range(20)])
    replacing.start()
    answers = []
    while replacing.is_alive():  # a model replaced under the queries: the old one, none for an instant, or the new
        answers.append(filled.post("/v1/databases/k/query", content=body, params={"verify_top": 0}))
    replacing.join()
    assert answers and all(answer.status_code == 200 for answer in answers), [a.text for a in answers][:3]
    assert sorted(p.name for p in (filled.data / "databases/k").iterdir() if "pose_model" in p.name) == ["pose_model"]


def test_a_database_deleted_or_replaced_under_a_reader(filled, real_data):
    from lidarplace.index import DatabaseError
    from lidarplace.service.errors import Conflict, NotFound

    databases = filled.app.state.databases
    with pytest.raises(NotFound, match="was deleted while"), databases.reading("k") as database:
        assert filled.delete("/v1/databases/k").status_code == 204
        len(database)  # this thread's first read of it: the database is gone
    with pytest.raises(DatabaseError, match="closed"):  # closed when its last reader left
        len(database)
    assert filled.post("/v1/databases", json={"name": "k", "encoder": "scancontext"}).status_code == 201
    with pytest.raises(Conflict, match="replaced while"), databases.reading("k") as database:
        assert filled.delete("/v1/databases/k").status_code == 204
        assert filled.post("/v1/databases", json={"name": "k", "encoder": "scancontext"}).status_code == 201
        assert len(database) == 0  # a thread that read it before goes on reading the old one
        database.get(12345)  # and of a replaced one a 409


def test_trajectory_lists_the_places_with_a_pose_by_session_and_frame(filled, real_data):
    body = (real_data / "kitti00/000094.bin").read_bytes()
    assert filled.post("/v1/databases/k/places", params={"session": "01", "frame": 3}, content=body).status_code == 201
    trajectory = filled.get("/v1/databases/k/trajectory").json()  # the place without a pose is left out
    assert trajectory == {"ids": [1, 2, 3, 4], "sessions": ["00"] * 4, "frames": [94, 95, 198, 199],
                          "timestamps": pytest.approx([9.4, 9.5, 19.8, 19.9]), "x": [94.0, 95.0, 198.0, 199.0],
                          "y": [0.0] * 4}
    assert filled.post("/v1/databases", json={"name": "empty"}).status_code == 201
    assert filled.get("/v1/databases/empty/trajectory").json() == {key: [] for key in trajectory}
    assert_error(filled.get("/v1/databases/nope/trajectory"), 404, "not_found", "'nope'")


def test_the_page_is_served_at_the_root_without_a_key(tmp_path):
    create_api_key(tmp_path / "var", "tests")
    with TestClient(create_app(Settings(data=tmp_path / "var", demo=False, read_auth=True))) as client:
        assert client.get("/", follow_redirects=False).headers["location"] == "/ui/"
        page = client.get("/ui/")
        assert page.status_code == 200 and "<title>lidarplace</title>" in page.text
        assert "javascript" in client.get("/ui/app.js").headers["content-type"]
        assert_error(client.get("/v1/databases"), 401, "unauthenticated")  # the data behind it still needs the key
