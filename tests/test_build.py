import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from lidarplace.clients.cli import app
from lidarplace.clients.options import encoder_for_sensor, encoder_spec
from lidarplace.index import PlaceDatabase
from lidarplace.index.build import build_database
from lidarplace.models.checkpoint import save_checkpoint
from lidarplace.models.encoder import EncoderError, get_encoder
from lidarplace.scans.sequence import write_sequence

runner = CliRunner()
FRAMES = 300


def scene(frame: int) -> np.ndarray:
    """A small scan whose wall heights change along the route, so every frame has its own context."""
    rng = np.random.default_rng(frame)
    azimuth = rng.uniform(0, 2 * np.pi, 3000)
    distance = rng.uniform(2, 60, azimuth.size)
    height = np.sin(3 * azimuth + frame / 7) + distance / 15
    return np.column_stack([distance * np.cos(azimuth), distance * np.sin(azimuth), height]).astype(np.float32)


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    path = tmp_path_factory.mktemp("sequences") / "route"
    poses = np.tile(np.eye(4), (FRAMES, 1, 1))
    poses[:, 0, 3] = np.arange(FRAMES) * 2.0
    write_sequence(path, (scene(f) for f in range(FRAMES)), poses=poses, times=np.arange(FRAMES) * 0.1)
    return path


def build(*args):
    result = runner.invoke(app, ["build", *map(str, args)])
    return result, (json.loads(result.stdout.strip().splitlines()[-1]) if result.exit_code == 0 else None)


def test_build_stores_every_kth_frame_with_its_metadata(sequence, tmp_path):
    result, report = build("--sequence", sequence, "--db", tmp_path / "db", "--encoder", "scancontext", "--every", 5,
                           "--batch-size", 7)
    assert result.exit_code == 0, result.output
    assert report["frames"] == report["added"] == report["places"] == FRAMES // 5 and report["skipped"] == 0
    encoder = get_encoder("scancontext")
    with PlaceDatabase.open(tmp_path / "db", encoder=encoder) as db:
        assert db.sessions() == ["route"] and db.frames("route") == set(range(0, FRAMES, 5))
        query = encoder.describe(scene(35))
        top = db.search_descriptions(encoder, [query], k=1)[0][0]
        assert top.place.frame == 35 and top.distance == pytest.approx(0.0, abs=1e-9)
        assert top.place.pose[0, 3] == 70.0 and top.place.timestamp == pytest.approx(3.5)
        assert top.place.source.endswith("000035.bin")
    result, report = build("--sequence", sequence, "--db", tmp_path / "db", "--encoder", "scancontext", "--every", 5)
    assert report["added"] == 0 and report["skipped"] == FRAMES // 5  # nothing twice


def test_killed_build_resumes_without_duplicates(sequence, tmp_path):
    database = tmp_path / "db"
    child = subprocess.Popen(
        # the build command alone: the whole `lidarplace` app imports torch, seconds before the build starts
        [sys.executable, "-c", "import typer; from lidarplace.clients.cli_build import build; typer.run(build)",
         "--sequence", str(sequence), "--db", str(database), "--batch-size", "1"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ, "TQDM_DISABLE": "1"},
    )
    stored = 0
    deadline = time.monotonic() + 60
    while stored < 10 and time.monotonic() < deadline:
        time.sleep(0.02)
        if (database / "manifest.json").exists():
            with PlaceDatabase.open(database) as reader:
                stored = len(reader)
    child.send_signal(signal.SIGKILL)
    child.wait()
    with PlaceDatabase.open(database) as reader:
        before = reader.frames("route")
    assert 10 <= len(before) < FRAMES, "the build was not stopped half way"
    assert before == set(range(len(before)))

    result, report = build("--sequence", sequence, "--db", database)
    assert result.exit_code == 0, result.output
    assert report["skipped"] == len(before) and report["added"] == FRAMES - len(before)
    with PlaceDatabase.open(database) as db:
        assert len(db) == FRAMES and db.frames("route") == set(range(FRAMES))


def test_build_errors_are_one_line(sequence, tmp_path):
    result, _ = build("--sequence", tmp_path / "missing", "--db", tmp_path / "db")
    assert result.exit_code == 2 and "error:" in result.output and not (tmp_path / "db").exists()
    result, _ = build("--sequence", sequence, "--db", tmp_path / "db", "--encoder", "nope")
    assert result.exit_code == 2 and "unknown encoder 'nope'" in result.output
    build_database(sequence, tmp_path / "db", get_encoder("scancontext"), every=40)
    result, _ = build("--sequence", sequence, "--db", tmp_path / "db", "--encoder", "scancontext",
                      "--option", "mounting_height=1.73")
    assert result.exit_code == 2 and "built by encoder 'scancontext'" in result.output
    result, _ = build("--sequence", sequence, "--db", tmp_path / "db", "--option", "rings")
    assert result.exit_code == 2 and "expected KEY=VALUE" in result.output
    with pytest.raises(ValueError, match="every must be a positive integer"):
        build_database(sequence, tmp_path / "db2", get_encoder("scancontext"), every=0)


def test_a_database_built_with_no_rerank_ranks_by_cosine_and_keeps_its_choice(sequence, tmp_path):
    for name, extra in (("cosine", ["--no-rerank"]), ("exact", [])):
        result, _ = build("--sequence", sequence, "--db", tmp_path / name, "--encoder", "scancontext", "--every", 10,
                          *extra)
        assert result.exit_code == 0, result.output
    encoder = get_encoder("scancontext")
    noisy = scene(35) + np.random.default_rng(0).normal(0, 0.3, (3000, 3)).astype(np.float32)
    query = encoder.describe(noisy)
    with PlaceDatabase.open(tmp_path / "cosine", encoder=encoder) as db:
        assert not db.reranks
        found = db.search_descriptions(encoder, [query], k=5)[0]
    places = [encoder.describe(scene(match.place.frame)) for match in found]
    cosine = [1.0 - float(np.dot(query.vector, place.vector)) for place in places]
    assert [match.distance for match in found] == pytest.approx(cosine, abs=1e-6) and cosine == sorted(cosine)
    with PlaceDatabase.open(tmp_path / "exact", encoder=encoder) as db:
        assert db.reranks
        exact = db.search_descriptions(encoder, [query], k=5)[0]
    exact_places = np.stack([encoder.describe(scene(match.place.frame)).payload for match in exact])
    assert [match.distance for match in exact] == pytest.approx(encoder.rerank(query.payload, exact_places).distances)
    assert exact[0].distance != pytest.approx(found[0].distance, abs=1e-3)
    result, _ = build("--sequence", sequence, "--db", tmp_path / "cosine", "--encoder", "scancontext", "--every", 5)
    assert result.exit_code == 2 and "ranks its queries by cosine alone" in result.output


def test_a_database_built_from_a_checkpoint_is_located_with_its_encoder_option(sequence, tmp_path):
    trained = get_encoder("bspr", weights="random", dim=32, bev_width=16, point_width=16, clusters=4, voxel_width=8,
                          heads=2, preprocess={"points": 256, "max_voxels": 2048})
    save_checkpoint(tmp_path / "ckpt", "bspr", {"preprocess": trained.preprocess,
                                                "network": trained.config["network"]}, trained.network.state_dict())
    result, _ = build("--sequence", sequence, "--db", tmp_path / "db", "--encoder", "bspr", "--every", 50,
                      "--option", f"checkpoint={tmp_path / 'ckpt'}", "--no-rerank")
    assert result.exit_code == 0, result.output
    manifest = json.loads((tmp_path / "db" / "manifest.json").read_text())
    assert manifest["encoder"]["checkpoint"] == str((tmp_path / "ckpt").resolve())  # the weights: config_hash
    scan = sequence / "velodyne" / "000100.bin"
    refused = runner.invoke(app, ["locate", str(scan), "--db", str(tmp_path / "db"), "--verify-top", "0"])
    assert refused.exit_code == 2 and "--encoder-option checkpoint=FOLDER" in refused.output
    located = runner.invoke(app, ["locate", str(scan), "--db", str(tmp_path / "db"), "--verify-top", "0",
                                  "--encoder-option", f"checkpoint={tmp_path / 'ckpt'}"])
    assert located.exit_code == 0, located.output
    assert json.loads(located.stdout)["matches"][0]["frame"] == 100


def test_a_narrow_sensor_gives_the_encoder_its_field_of_view(sequence, tmp_path):
    result, report = build("--sequence", sequence, "--db", tmp_path / "db", "--encoder", "scancontext", "--every", 50,
                           "--sensor", "livox-avia")
    assert result.exit_code == 0, result.output
    with PlaceDatabase.open(tmp_path / "db") as db:
        assert db.manifest["encoder"]["config"]["fov_deg"] == 70.4
    result, _ = build("--sequence", sequence, "--db", tmp_path / "db2", "--encoder", "scancontext", "--every", 50,
                      "--sensor", "livox-avia", "--option", "fov_deg=90")  # an option given wins
    with PlaceDatabase.open(tmp_path / "db2") as db:
        assert db.manifest["encoder"]["config"]["fov_deg"] == 90
    result, _ = build("--sequence", sequence, "--db", tmp_path / "db3", "--encoder", "scancontext", "--every", 50,
                      "--sensor", "hdl64")  # sees all around: nothing changes
    with PlaceDatabase.open(tmp_path / "db3") as db:
        assert "fov_deg" not in db.manifest["encoder"]["config"]
    result, _ = build("--sequence", sequence, "--db", tmp_path / "db4", "--sensor", "avia")
    assert result.exit_code == 2 and "unknown sensor profile 'avia'" in result.output
    assert not (tmp_path / "db4").exists()


def test_an_encoder_without_a_field_of_view_is_built_without_one_and_says_so():
    warnings = []
    encoder = encoder_for_sensor("logpr", {}, "livox-avia", warnings.append)
    assert encoder.name == "logpr" and "fov_deg" not in encoder.preprocess
    assert warnings == ["encoder 'logpr' takes no field of view: it encodes the livox-avia scans (70.4 degrees "
                        "ahead) as if they came from all around"]
    assert encoder_for_sensor("bspr", {}, "livox-avia", warnings.append).preprocess["fov_deg"] == 70.4


def test_a_benchmark_encoder_spec_names_the_encoder_its_checkpoint_and_options():
    assert encoder_spec("bspr") == ("bspr", {})
    assert encoder_spec("bspr=var/runs/x,fov_deg=70.4,name=a") == (
        "bspr", {"checkpoint": "var/runs/x", "fov_deg": 70.4, "name": "a"})
    with pytest.raises(EncoderError, match="expected KEY=VALUE"):
        encoder_spec("scancontext,70.4")
