"""Place scan copies: kept by default by every way of building a database, int16 centimetres, old float32 copies
still read, damaged ones a clear error, and a database built with the defaults answers with a verified pose."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from test_service_support import Server, street_scan, write_street
from typer.testing import CliRunner

from lidarplace.clients.cli import app
from lidarplace.clients.client import ApiError, LidarplaceClient
from lidarplace.index.build import build_database
from lidarplace.index.database import PlaceDatabase
from lidarplace.index.errors import DatabaseError
from lidarplace.index.store import Place
from lidarplace.localisation.place_scans import (
    FOLDER,
    MissingPlaceScan,
    PlaceScans,
    build_keeping_scans,
    downsample,
)
from lidarplace.models.scancontext import ScanContext
from lidarplace.scans.io import read_scan
from lidarplace.scans.synthetic import simulate
from lidarplace.service.app import create_app
from lidarplace.service.auth import create_api_key, hash_key
from lidarplace.service.demo import FRAMES, SEED, SENSOR, SESSIONS, WORLD
from lidarplace.service.settings import Settings

KEY = "lp_test_key"


def place(session: str, frame: int) -> Place:
    return Place(session=session, frame=frame, vector=np.zeros(1, np.float32))


def build(*arguments: str) -> dict:
    result = CliRunner().invoke(app, ["build", "--encoder", "scancontext", *arguments])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout.splitlines()[-1])


def test_lidarplace_build_keeps_copies_unless_told_not_to_and_a_continued_build_fills_the_gaps(tmp_path):
    street = write_street(tmp_path / "street", 6)
    kept = build("--sequence", str(street), "--db", str(tmp_path / "kept"), "--every", "2")
    assert kept["place_scans_kept"] == 3
    scans = PlaceScans(tmp_path / "kept")
    assert scans.manifest == {"voxel_size": 0.25, "format": "int16-cm"}
    assert all(scans.has("street", frame) for frame in (0, 2, 4))
    copy = scans.load(place("street", 2))
    points = read_scan(street / "velodyne" / "000002.bin").xyz
    assert copy.dtype == np.float32 and np.abs(copy - downsample(points)).max() <= 0.005 + 1e-6  # centimetres

    none = build("--sequence", str(street), "--db", str(tmp_path / "none"), "--every", "2", "--no-place-scans")
    assert none["place_scans_kept"] == 0 and not (tmp_path / "none" / FOLDER).exists()
    continued = build("--sequence", str(street), "--db", str(tmp_path / "none"))  # the defaults: every frame
    assert continued["added"] == 3 and continued["skipped"] == 3 and continued["place_scans_kept"] == 6
    assert all(PlaceScans(tmp_path / "none").has("street", frame) for frame in range(6))


def test_a_build_stopped_half_way_left_a_copy_of_every_place_it_stored(tmp_path):
    street = write_street(tmp_path / "street", 5)
    scans = PlaceScans(tmp_path / "db")

    def keep_until_frame_3(session: str, frame: int, points: np.ndarray) -> None:
        if frame == 3:
            raise OSError("disk full")
        scans.save(session, frame, points)

    with pytest.raises(OSError, match="disk full"):
        build_database(street, tmp_path / "db", ScanContext(), batch_size=2, keep_scan=keep_until_frame_3)
    with PlaceDatabase.open(tmp_path / "db") as database:
        assert database.frames("street") == {0, 1}  # the batch of frames 2 and 3 was never committed
    assert [scans.has("street", frame) for frame in range(5)] == [True, True, True, False, False]
    result, written = build_keeping_scans(street, tmp_path / "db", ScanContext(), batch_size=2)
    assert (result.added, result.skipped, written) == (3, 2, 3)
    assert all(scans.has("street", frame) for frame in range(5))


def test_old_float32_copies_still_load_and_their_database_stays_float32(tmp_path, real_data):
    points = read_scan(real_data / "kitti08_pair" / "001500.bin").xyz
    folder = tmp_path / "db" / FOLDER
    (folder / "08").mkdir(parents=True)
    (folder / "manifest.json").write_text(json.dumps({"voxel_size": 0.25}))  # as lidarplace wrote it before
    old = downsample(points)
    np.save(folder / "08" / "001500.npy", old)
    scans = PlaceScans(tmp_path / "db")
    assert scans.manifest == {"voxel_size": 0.25, "format": "float32"}
    assert np.array_equal(scans.load(place("08", 1500)), old)
    scans.save("08", 720, read_scan(real_data / "kitti08_pair" / "000720.bin").xyz)
    assert np.load(folder / "08" / "000720.npy").dtype == np.float32 and not (folder / "08" / "000720.npz").exists()


def test_a_damaged_copy_or_manifest_is_a_clear_error(tmp_path, real_data):
    scans = PlaceScans(tmp_path / "db")
    scans.save("08", 1500, read_scan(real_data / "kitti08_pair" / "001500.bin").xyz)
    path = tmp_path / "db" / FOLDER / "08" / "001500.npz"
    whole = path.read_bytes()
    path.write_bytes(whole[: len(whole) // 2])  # truncated
    with pytest.raises(MissingPlaceScan, match=r"001500.npz: a damaged place scan copy .*expected an .npz with an "
                                               r"int16 \(N, 3\) array `centimetres`. Delete it"):
        scans.load(place("08", 1500))
    path.write_bytes(b"")
    with pytest.raises(MissingPlaceScan, match="a damaged place scan copy"):
        scans.load(place("08", 1500))
    np.savez_compressed(path, centimetres=np.zeros((4, 2), np.int16))
    with pytest.raises(MissingPlaceScan, match=r"holds a int16 array of shape \(4, 2\)"):
        scans.load(place("08", 1500))

    legacy = tmp_path / "legacy" / FOLDER
    (legacy / "08").mkdir(parents=True)
    (legacy / "manifest.json").write_text(json.dumps({"voxel_size": 0.25}))
    buffer = (legacy / "08" / "000001.npy")
    np.save(buffer, np.ones((100, 3), np.float32))
    buffer.write_bytes(buffer.read_bytes()[:300])
    with pytest.raises(MissingPlaceScan, match=r"000001.npy: a damaged place scan copy .*expected a float32"):
        PlaceScans(tmp_path / "legacy").load(place("08", 1))

    (tmp_path / "db" / FOLDER / "manifest.json").write_text("{")
    with pytest.raises(DatabaseError, match="not a place scans manifest"):
        PlaceScans(tmp_path / "db").load(place("08", 1500))
    (tmp_path / "db" / FOLDER / "manifest.json").write_text(json.dumps({"voxel_size": 0.25, "format": "float8"}))
    with pytest.raises(DatabaseError, match="format 'float8'; expected one of int16-cm, float32"):
        PlaceScans(tmp_path / "db").load(place("08", 1500))


def test_a_database_created_by_the_service_keeps_copies_of_its_places_unless_told_not_to(tmp_path):
    data = tmp_path / "var"
    key = create_api_key(data, "tests")
    body = {"content": street_scan(1).tobytes(), "headers": {"content-type": "application/x-kitti-bin"}}
    with TestClient(create_app(Settings(data=data, demo=False)), headers={"x-api-key": key}) as service:
        for name, keeps in (("kept", True), ("none", False)):
            created = service.post("/v1/databases", json={"name": name, **({} if keeps else {"place_scans": False})})
            assert created.status_code == 201, created.text
            added = service.post(f"/v1/databases/{name}/places", params={"session": "s", "frame": 3}, **body)
            assert added.status_code == 201, added.text
            assert PlaceScans(data / "databases" / name).voxel_size == (0.25 if keeps else None)
            assert PlaceScans(data / "databases" / name).has("s", 3) == keeps
        refused = service.post("/v1/databases/kept/places", params={"session": ".hidden", "frame": 0}, **body)
        assert refused.status_code == 422 and "cannot name a folder" in refused.text
        assert service.get("/v1/databases/kept").json()["places"] == 1  # nothing stored
        copy = (data / "databases" / "kept" / FOLDER / "s" / "000003.npz").read_bytes()
        other = {"content": street_scan(2).tobytes(), "headers": {"content-type": "application/x-kitti-bin"}}
        again = service.post("/v1/databases/kept/places", params={"session": "s", "frame": 3}, **other)
        assert again.status_code == 422 and "stored already" in again.text  # refused, and its copy kept
        assert (data / "databases" / "kept" / FOLDER / "s" / "000003.npz").read_bytes() == copy



def test_an_added_place_has_its_copy_before_it_is_committed(tmp_path, monkeypatch):
    data = tmp_path / "var"
    key = create_api_key(data, "tests")
    committed = []
    original = PlaceDatabase.add

    def add(database, places):  # what a crash right after the commit would leave
        committed.extend(PlaceScans(database.path).has(p.session, p.frame) for p in places)
        return original(database, places)

    monkeypatch.setattr(PlaceDatabase, "add", add)
    body = {"content": street_scan(1).tobytes(), "headers": {"content-type": "application/x-kitti-bin"}}
    with TestClient(create_app(Settings(data=data, demo=False)), headers={"x-api-key": key}) as service:
        assert service.post("/v1/databases", json={"name": "kept"}).status_code == 201
        added = service.post("/v1/databases/kept/places", params={"session": "s", "frame": 3}, **body)
        assert added.status_code == 201, added.text
    assert committed == [True]

def test_databases_built_with_the_defaults_answer_with_a_verified_pose_through_serve(tmp_path):
    """The three ways of building: `lidarplace build`, a build job, POST /v1/databases and its places, each with
    the defaults (the bspr encoder); a query of the second session is then registered onto its place."""
    data = tmp_path / "var"
    simulate(WORLD, SEED, SESSIONS, FRAMES, SENSOR, data / "sequences" / "w", progress=False)
    places = data / "sequences" / "w" / "00"
    built = subprocess.run([str(Path(sys.executable).with_name("lidarplace")), "build", "--sequence", str(places),
                            "--db", str(data / "databases" / "cli")], capture_output=True, text=True, timeout=300)
    assert built.returncode == 0, built.stderr
    assert json.loads(built.stdout)["place_scans_kept"] == FRAMES
    query = data / "sequences" / "w" / "01" / "velodyne" / "000005.bin"
    truth = np.loadtxt(data / "sequences" / "w" / "01" / "poses.txt")[5].reshape(3, 4)
    poses = np.loadtxt(places / "poses.txt")
    with Server(data, api_key_hashes=json.dumps([hash_key(KEY)])) as server, \
            LidarplaceClient(server.url, api_key=KEY) as client:
        job = client.wait_job(client.submit_job("build", sequence="w/00", database="job").id, timeout=300, poll=0.2)
        assert job.state == "succeeded" and job.result["place_scans_kept"] == FRAMES, job
        client.create_database("posted")
        scans = sorted((places / "velodyne").glob("*.bin"))
        client.add_places("posted", scans, [{"session": "00", "frame": frame, "pose": pose.reshape(3, 4).tolist()}
                                            for frame, pose in enumerate(poses)])
        for name in ("cli", "job", "posted"):
            answer = client.query(name, query)
            verified = answer.pose_estimates.verified
            assert verified is not None and answer.ranked_by == "pose", name
            assert np.linalg.norm(np.asarray(verified.pose)[:3, 3] - truth[:, 3]) < 0.5, name

        for copy in (data / "databases" / "cli" / FOLDER / "00").iterdir():
            copy.write_bytes(copy.read_bytes()[:100])
        with pytest.raises(ApiError) as damaged:
            client.query("cli", query)
        assert damaged.value.status == 409 and "damaged place scan copy" in damaged.value.detail
