"""Builds on a local Ray cluster of 2 workers: the same database as one process, and a dying worker retried."""

import os
import sys

import numpy as np
import pytest
from test_build import scene

from lidarplace.index import PlaceDatabase
from lidarplace.index.build import build_database
from lidarplace.index.cluster import ClusterError, RayEncoding
from lidarplace.models.encoder import EncoderError, get_encoder
from lidarplace.models.scancontext import ScanContext
from lidarplace.scans.sequence import write_sequence

ray = pytest.importorskip("ray")
FRAMES = 40


class DiesOnceScanContext(ScanContext):
    """ScanContext whose worker process dies the first time it meets frame 21's batch (marked by a file)."""

    def __init__(self, marker: str):
        super().__init__()
        self.marker = marker

    def describe_batch(self, clouds):
        if any(len(c) == 3001 for c in clouds) and not os.path.exists(self.marker):
            open(self.marker, "w").close()
            os._exit(1)
        return super().describe_batch(clouds)


def test_no_running_cluster_is_named():  # first: before the module's cluster starts
    with pytest.raises(ClusterError, match="cannot join the Ray cluster at 'auto'.*ray start --head"):
        RayEncoding(ScanContext(), ".", address="auto")


@pytest.fixture(scope="module")
def cluster():
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this test module
    ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR", configure_logging=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    path = tmp_path_factory.mktemp("sequences") / "route"
    poses = np.tile(np.eye(4), (FRAMES, 1, 1))
    poses[:, 0, 3] = np.arange(FRAMES) * 2.0
    clouds = [scene(f) for f in range(FRAMES)]
    clouds[21] = np.concatenate([clouds[21], clouds[21][:1]])  # 3001 points: DiesOnceScanContext's cue
    write_sequence(path, clouds, poses=poses, times=np.arange(FRAMES) * 0.1)
    return path


def places(path):
    with PlaceDatabase.open(path) as database:
        stored = [database.get(row[0]) for row in database.trajectory()]
        return [(p.session, p.frame, p.timestamp, p.source, p.vector.tobytes(), p.payload.tobytes(), p.pose.tobytes())
                for p in stored]


@pytest.mark.parametrize("encoder", ["scancontext", "bspr"])
def test_a_ray_build_stores_what_one_process_stores(cluster, sequence, tmp_path, encoder):
    chosen = get_encoder(encoder) if encoder == "scancontext" else get_encoder(
        "bspr", weights="random", dim=32, bev_width=16, point_width=16, clusters=4, voxel_width=8, heads=2,
        preprocess={"points": 256, "max_voxels": 2048})
    every = 4 if encoder == "bspr" else 1
    frames = FRAMES // every
    reported = []
    alone = build_database(sequence, tmp_path / "alone", chosen, batch_size=4, every=every)
    kept = []  # the scans kept beside the database, read by this process
    spread = build_database(sequence, tmp_path / "ray", chosen, batch_size=4, every=every, ray="auto",
                            workers=2, progress=lambda done, total: reported.append((done, total)),
                            keep_scan=lambda session, frame, points: kept.append(frame))
    assert spread == alone and spread.added == frames and kept == list(range(0, FRAMES, every))
    assert reported[0] == (0, frames) and sum(done for done, _ in reported) == frames  # progress as one process
    if encoder == "bspr":  # one torch thread a worker against the test's own: equal within float tolerance
        for mine, theirs in zip(places(tmp_path / "alone"), places(tmp_path / "ray"), strict=True):
            assert mine[:4] == theirs[:4]
            assert np.allclose(np.frombuffer(mine[4], np.float32), np.frombuffer(theirs[4], np.float32), atol=1e-5)
    else:
        assert places(tmp_path / "ray") == places(tmp_path / "alone")


def test_a_worker_that_dies_has_its_batch_encoded_again(cluster, sequence, tmp_path):
    dying = DiesOnceScanContext(str(tmp_path / "died"))
    build_database(sequence, tmp_path / "alone", ScanContext(), batch_size=4)
    result = build_database(sequence, tmp_path / "ray", dying, batch_size=4, ray="auto", workers=2)
    assert (tmp_path / "died").exists() and result.added == FRAMES
    assert places(tmp_path / "ray") == places(tmp_path / "alone")  # nothing lost, nothing stored twice


def test_a_scan_the_encoder_refuses_is_its_own_error(cluster, tmp_path):
    write_sequence(tmp_path / "far", [scene(0), scene(1) + 500.0], poses=np.tile(np.eye(4), (2, 1, 1)))
    with pytest.raises(EncoderError, match="no points within 80.0 m"):
        build_database(tmp_path / "far", tmp_path / "db", ScanContext(), ray="auto", workers=1)




def test_build_and_evaluate_commands_on_ray(cluster, sequence, tmp_path):
    import json

    from typer.testing import CliRunner

    from lidarplace.clients.cli import app

    runner = CliRunner()
    built = runner.invoke(app, ["build", "--sequence", str(sequence), "--db", str(tmp_path / "db"), "--encoder",
                                "scancontext", "--ray", "auto", "--ray-workers", "2"])
    assert built.exit_code == 0, built.output
    assert json.loads(built.stdout.strip().splitlines()[-1])["added"] == FRAMES
    reports = []
    for extra in ([], ["--ray", "auto"]):
        out = tmp_path / f"report{len(extra)}"
        result = runner.invoke(app, ["evaluate", "--sequence", str(sequence), "--protocol", "kitti-logg3d",
                                     "--encoder", "scancontext", "--rerank", "--set", "time_exclusion=0.5",
                                     "--set", "positive_radius=12",
                                     "--out", str(out), *extra])
        assert result.exit_code == 0, result.output
        reports.append(json.loads((out / "report.json").read_text())["metrics"])
    assert reports[0] == reports[1] and 0 < reports[0]["recall_at_1"] < 1
    refused = runner.invoke(app, ["build", "--sequence", str(sequence), "--db", str(tmp_path / "db2"),
                                  "--ray-workers", "2"])
    assert refused.exit_code == 2 and "pass --ray local, auto or HOST:PORT" in refused.output


def test_service_jobs_encode_on_the_configured_cluster(cluster, sequence, tmp_path):
    from lidarplace.service.jobs.kinds import Context, run_build, run_evaluate
    from lidarplace.service.schemas import BuildParams, EvaluateParams
    from lidarplace.service.settings import Settings

    answers, notes = [], []
    for address in (None, "auto"):
        settings = Settings(data=tmp_path / f"data-{address}", job_roots=[sequence.parent], ray_address=address,
                            ray_workers=2 if address else None, demo=False)
        (tmp_path / f"artifacts-{address}").mkdir()
        context = Context(settings, tmp_path / f"artifacts-{address}", lambda fraction, note: notes.append(note))
        built = run_build(BuildParams(sequence=str(sequence), database="route", encoder="scancontext"), context)
        report = run_evaluate(EvaluateParams(protocol="kitti-logg3d", sequence=str(sequence), encoder="scancontext",
                                             rerank=True, overrides={"time_exclusion": 0.5, "positive_radius": 12}),
                              context)
        answers.append((built, report["recall_at_1"], report["max_f1"]))
        assert places(settings.databases_dir / "route") == places(tmp_path / "data-None/databases/route")
    assert answers[0] == answers[1] and notes[-1] == f"encoded {FRAMES} of {FRAMES} frames"
