"""`lidarplace groundtruth` and `lidarplace evaluate` on small synthetic sequences written to disk."""

import csv
import json

import numpy as np
import pytest
from conftest import DATA
from typer.testing import CliRunner

from lidarplace.clients.cli import app
from lidarplace.evaluation.groundtruth import load_groundtruth
from lidarplace.scans.sequence import write_sequence

runner = CliRunner()
FRAMES = 48


def make_world(seed=0):
    """Boxes of random heights on a 120 m square: the same world for every session."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-60, 60, size=(150, 2))
    heights = rng.uniform(1, 8, size=150)
    offsets = rng.uniform(-1.5, 1.5, size=(150, 40, 2))
    xy = (centres[:, None, :] + offsets).reshape(-1, 2)
    z = (rng.uniform(0, 1, size=(150, 40)) * heights[:, None]).reshape(-1)
    return np.column_stack([xy, z - 1.7]).astype(np.float64)


def write_session(folder, world, phase, frames=FRAMES, radius=20.0):
    """Two laps of a 20 m circle, a frame every 2 s (48 s a lap), scans seen from each pose within 50 m."""
    angles = phase + np.linspace(0, 4 * np.pi, frames, endpoint=False)
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, 0, 3], poses[:, 1, 3] = radius * np.cos(angles), radius * np.sin(angles)
    yaw = angles + np.pi / 2
    poses[:, 0, 0], poses[:, 0, 1] = np.cos(yaw), -np.sin(yaw)
    poses[:, 1, 0], poses[:, 1, 1] = np.sin(yaw), np.cos(yaw)
    scans = []
    for pose in poses:
        local = (world - pose[:3, 3]) @ pose[:3, :3]
        seen = local[np.linalg.norm(local[:, :2], axis=1) < 50]
        scans.append(np.column_stack([seen, np.ones(len(seen))]).astype(np.float32))
    write_sequence(folder, scans, poses, 2.0 * np.arange(frames))
    return poses


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    root = tmp_path_factory.mktemp("sessions")
    world = make_world()
    write_session(root / "morning", world, 0.0)
    write_session(root / "evening", world, 0.05)
    return root


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def metrics(folder):
    return json.loads((folder / "report.json").read_text())["metrics"]


def test_within_sequence_encoder_and_descriptor_forms_agree(sessions, tmp_path):
    sequence = sessions / "morning"
    encoded = run("evaluate", "--sequence", sequence, "--encoder", "scancontext", "--no-rerank", "--protocol",
                  "kitti-logg3d", "--out", tmp_path / "encoder")
    assert encoded.exit_code == 0, encoded.output
    assert "recall@1" in encoded.output and "warning" not in encoded.output
    for name in ("report.json", "queries.csv", "pr_curve.png", "recall_at_n.png", "descriptors_morning.npy"):
        assert (tmp_path / "encoder" / name).is_file()
    assert (tmp_path / "encoder" / "pr_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = json.loads((tmp_path / "encoder" / "report.json").read_text())
    assert report["manifest"]["protocol"]["time_exclusion"] == 30.0
    assert report["manifest"]["descriptors"]["encoder"]["name"] == "scancontext"
    assert report["manifest"]["versions"]["numpy"] == np.__version__
    # Frames 15..47 are queries (30 s after the start); frames 24..47 (second lap) revisit frames 0..23.
    assert report["metrics"]["num_queries"] == 33 and report["metrics"]["num_with_positive"] == 24
    assert report["metrics"]["warnings"] == []  # 40 m across: wrong matches beyond the 20 m band exist
    with open(tmp_path / "encoder" / "queries.csv") as stream:
        rows = list(csv.DictReader(stream))
    assert [int(row["query_id"]) for row in rows] == list(range(15, 48))
    assert {row["outcome"] for row in rows} <= {"TP", "FP", "TN", "FN", "ignored"}

    again = run("evaluate", "--sequence", sequence, "--descriptors", tmp_path / "encoder" / "descriptors_morning.npy",
                "--protocol", "kitti-logg3d", "--out", tmp_path / "files")
    assert again.exit_code == 0, again.output
    assert metrics(tmp_path / "files") == metrics(tmp_path / "encoder")


def test_across_sessions_pair_and_every_pair(sessions, tmp_path):
    pair = run("evaluate", "--db-sequence", sessions / "morning", "--query-sequence", sessions / "evening",
               "--encoder", "scancontext", "--rerank", "--protocol", "pnv", "--out", tmp_path / "pair")
    assert pair.exit_code == 0, pair.output
    result = metrics(tmp_path / "pair")
    assert [(p["database"], p["query"]) for p in result["pairs"]] == [("morning", "evening")]
    assert result["pairs"][0]["one_percent_k"] == 1
    assert result["recall_at_1"] > 0.9  # the same world seen 1 m apart
    files = [tmp_path / "pair" / f"descriptors_{name}.npy" for name in ("morning", "evening")]
    every = run("evaluate", "--session", sessions / "morning", "--session", sessions / "evening",
                "--session-descriptors", files[0], "--session-descriptors", files[1], "--protocol", "pnv",
                "--out", tmp_path / "every")
    assert every.exit_code == 0, every.output
    assert len(metrics(tmp_path / "every")["pairs"]) == 2
    assert "mean over 2 pairs" in every.output


def test_evaluate_with_defaults_scores_what_a_database_built_with_defaults_answers(sessions, tmp_path):
    from lidarplace.index.database import PlaceDatabase
    from lidarplace.localisation.locate import Localiser, database_encoder
    from lidarplace.scans.sequence import open_sequence

    # 2.6 m off the morning's circle, between its frames: there bspr's cosine and its match-map re-ranking pick
    # other top-1 places for 28 of the 48 queries, so a cosine evaluation would not agree with the database
    write_session(tmp_path / "dusk", make_world(), 0.13)
    done = run("evaluate", "--db-sequence", sessions / "morning", "--query-sequence", tmp_path / "dusk",
               "--protocol", "pnv", "--set", "num_recall=1", "--out", tmp_path / "eval")
    assert done.exit_code == 0, done.output
    built = run("build", "--sequence", sessions / "morning", "--db", tmp_path / "db")
    assert built.exit_code == 0, built.output
    with open(tmp_path / "eval" / "queries.csv") as stream:
        scored = {int(row["query_id"]): int(row["top1_id"]) for row in csv.DictReader(stream)}
    query = open_sequence(tmp_path / "dusk")
    with PlaceDatabase.open(tmp_path / "db") as database:
        assert database.reranks and database.manifest["encoder"]["name"] == "bspr"
        localiser = Localiser(database, database_encoder(database))
        # the retrieval the protocol scores: the database keeps place scans, so a default query would also be
        # registered and ranked by its verified pose (verify_top=0: by descriptor, as an evaluation ranks)
        answered = {frame: localiser.locate(query.read(frame).points, top_n=1, verify_top=0).matches[0].place.frame
                    for frame in scored}
    # the two laps pass the same poses, so frames k and k + 24 tie: compare the places' positions
    positions = open_sequence(sessions / "morning").poses[:, :2, 3]
    assert np.allclose(positions[list(answered.values())], positions[list(scored.values())])
    report = json.loads((tmp_path / "eval" / "report.json").read_text())
    assert report["manifest"]["descriptors"]["rerank"] is True


def test_a_protocol_that_cannot_count_an_error_is_reported(tmp_path):
    room = tmp_path / "room"
    write_session(room, make_world(), 0.0, radius=6.0)  # 12 m across: inside kitti-logg3d's 20 m band
    descriptors = tmp_path / "random.npy"
    rows = np.random.default_rng(0).normal(size=(FRAMES, 8))
    np.save(descriptors, (rows / np.linalg.norm(rows, axis=1, keepdims=True)).astype(np.float32))
    band = run("evaluate", "--sequence", room, "--descriptors", descriptors, "--protocol", "kitti-logg3d",
               "--out", tmp_path / "band")
    assert band.exit_code == 0, band.output
    assert ("warning: kitti-logg3d: every database frame of all 33 queries lies within the 20 m ignore band"
            in band.output) and "--set ignore_radius=none" in band.output
    [warning] = metrics(tmp_path / "band")["warnings"]
    assert warning | {"message": None} == {"kind": "no-false-positive", "field": "ignore_radius", "value": 20.0,
                                           "num_affected": 33, "num_queries": 33, "share": 1.0, "degenerate": True,
                                           "message": None}
    truth = run("groundtruth", "--sequence", room, "--protocol", "kitti-logg3d", "--out", tmp_path)
    assert truth.exit_code == 0 and f"warning: {warning['message']}" in truth.output
    no_band = run("evaluate", "--sequence", room, "--descriptors", descriptors, "--protocol", "kitti-logg3d",
                  "--set", "ignore_radius=none", "--out", tmp_path / "no_band")
    assert no_band.exit_code == 0 and "warning" not in no_band.output
    assert metrics(tmp_path / "no_band")["warnings"] == []


def test_groundtruth_command(sessions, tmp_path):
    done = run("groundtruth", "--sequence", sessions / "morning", "--protocol", "kitti-logg3d", "--out", tmp_path)
    assert done.exit_code == 0, done.output
    assert "33 queries among 48 frames, 24 with a positive" in done.output
    truth, values = load_groundtruth(tmp_path / "is_revisit_D-3_T-30.npz")
    assert values["name"] == "kitti-logg3d" and truth.has_positive.sum() == 24
    across = run("groundtruth", "--sequence", sessions / "evening", "--db-sequence", sessions / "morning",
                 "--protocol", "pnv", "--set", "positive_radius=2", "--out", tmp_path)
    assert across.exit_code == 0, across.output
    truth, values = load_groundtruth(tmp_path / "positives_D-2_2D.npz")
    assert values["positive_radius"] == 2.0 and truth.has_positive.all()


def test_groundtruth_from_pose_files_finds_the_published_kitti00_count(tmp_path):
    done = run("groundtruth", "--poses", DATA / "kitti00" / "poses_00.csv", "--frame-period", 0.10363,
               "--protocol", "kitti-logg3d", "--out", tmp_path)
    assert done.exit_code == 0, done.output
    assert "4251 queries among 4541 frames, 774 with a positive" in done.output
    assert (tmp_path / "is_revisit_D-3_T-30.npz").is_file()
    hku = DATA / "hku_1"
    done = run("groundtruth", "--poses", hku / "optimized_poses.txt", "--times", hku / "times.txt",
               "--protocol", "kitti-logg3d", "--out", tmp_path)
    assert "230 queries among 314 frames, 40 with a positive" in done.output
    missing = run("groundtruth", "--poses", DATA / "kitti00" / "poses_00.csv", "--protocol", "kitti-logg3d",
                  "--out", tmp_path)
    assert missing.exit_code == 2 and "pass --frame-period" in missing.output
    both = run("groundtruth", "--sequence", hku, "--poses", hku / "optimized_poses.txt", "--protocol",
               "kitti-logg3d")
    assert both.exit_code == 2 and "one of them" in both.output


def test_without_an_encoder_or_descriptors_the_default_encoder_encodes(sessions, tmp_path):
    done = run("evaluate", "--sequence", sessions / "morning", "--protocol", "kitti-logg3d", "--out", tmp_path)
    assert done.exit_code == 0, done.output
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["manifest"]["descriptors"]["encoder"]["name"] == "bspr"
    assert np.load(tmp_path / "descriptors_morning.npy").shape == (FRAMES, 256)


@pytest.mark.parametrize(("args", "message"), [
    (["--protocol", "kitti"], "unknown protocol 'kitti'"),
    (["--protocol", "kitti-logg3d", "--set", "radius=5"], "unknown protocol field(s) 'radius'"),
    (["--protocol", "pnv"], "it needs a database session"),
    (["--protocol", "kitti-logg3d", "--encoder", "scancontext", "--descriptors", "x.npy"], "not both"),
    (["--protocol", "kitti-logg3d", "--encoder", "nope"], "unknown encoder 'nope'"),
    (["--protocol", "kitti-logg3d", "--descriptors", "missing.npy"], "not a .npy descriptor array"),
    (["--protocol", "kitti-logg3d", "--descriptors", "x.npy", "--rerank"], "--rerank needs --encoder"),
    (["--protocol", "kitti-logg3d", "--db-descriptors", "x.npy"], "--sequence takes --descriptors"),
])
def test_bad_evaluate_options(sessions, tmp_path, args, message):
    done = run("evaluate", "--sequence", sessions / "morning", "--out", tmp_path / "out", *args)
    assert done.exit_code == 2
    assert message in done.output


def test_bad_descriptor_files(sessions, tmp_path):
    short = tmp_path / "short.npy"
    np.save(short, np.eye(4, dtype=np.float32))
    done = run("evaluate", "--sequence", sessions / "morning", "--descriptors", short, "--protocol", "kitti-logg3d",
               "--out", tmp_path / "out")
    assert done.exit_code == 2 and "4 descriptors for 48 frames" in done.output
    nan = tmp_path / "nan.npy"
    values = np.tile(np.eye(1, 4, dtype=np.float32), (FRAMES, 1))
    values[7] = np.nan
    np.save(nan, values)
    done = run("evaluate", "--sequence", sessions / "morning", "--descriptors", nan, "--protocol", "kitti-logg3d",
               "--out", tmp_path / "out")
    assert done.exit_code == 2 and "NaN" in done.output
