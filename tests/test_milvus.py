"""A place database whose vectors live in a Milvus collection (an embedded milvus-lite file): the answers of the
FAISS database, filters as Milvus expressions, readers beside the writer, and a writer that died mid-update."""

from pathlib import Path

import numpy as np
import pytest

from lidarplace.index import PlaceDatabase, PlaceFilter
from lidarplace.index.milvus import MilvusError, MilvusVectors, expression
from lidarplace.index.store import Place
from lidarplace.models.encoder import Reranked, get_encoder

pytest.importorskip("pymilvus")
pytest.importorskip("milvus_lite")
DIM = 16
ENCODER = get_encoder("scancontext", rings=DIM)
KITTI_BIN = {"content-type": "application/x-kitti-bin"}


def places(count: int, seed: int = 0) -> list[Place]:
    rng = np.random.default_rng(seed)
    vectors = rng.normal(size=(count, DIM)).astype(np.float32)
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    out = []
    for i, vector in enumerate(vectors):
        pose = np.eye(4)
        pose[:2, 3] = (i % 10) * 3.0, (i // 10) * 3.0
        out.append(Place(session=f"s{i % 3}", frame=i, vector=vector, payload=rng.normal(size=4).astype(np.float32),
                         timestamp=float(i) if i % 7 else None, pose=pose if i % 11 else None))
    return out


def answers(database: PlaceDatabase, queries: np.ndarray, **options) -> list[list[tuple]]:
    return [[(m.place.id, m.place.frame, round(m.score, 5)) for m in found]
            for found in database.search_batch(queries, **options)]


FILTERS = [None, PlaceFilter(sessions=["s1", "s2"]), PlaceFilter(time_range=(10.0, 60.0)),
           PlaceFilter(near=(9.0, 6.0), radius=7.0), PlaceFilter(sessions=["s0"], time_range=(None, 50.0),
                                                                 near=(12.0, 12.0), radius=5.0),
           PlaceFilter(sessions=['with "quotes"'])]


@pytest.fixture()
def pair(tmp_path):
    """The same places in a FAISS database and in a Milvus-backed one."""
    stored = places(120)
    faiss_db = PlaceDatabase.create(tmp_path / "faiss", ENCODER)
    milvus_db = PlaceDatabase.create(tmp_path / "milvus", ENCODER, milvus_uri=str(tmp_path / "milvus.db"))
    for database in (faiss_db, milvus_db):
        database.add(stored[:60])
        database.add(stored[60:])
    yield faiss_db, milvus_db, tmp_path
    faiss_db.close()
    milvus_db.close()


def test_a_milvus_database_answers_as_the_faiss_one(pair):
    faiss_db, milvus_db, _ = pair
    assert milvus_db.index_kind == "milvus" and milvus_db.manifest["index"]["kind"] == "milvus"
    from pymilvus import MilvusClient

    index, client = milvus_db.manifest["index"], MilvusClient(milvus_db.manifest["index"]["uri"])
    assert client.describe_index(index["collection"], "vector")["index_type"] == "FLAT"  # exact in milvus-lite
    client.close()
    queries = np.stack([p.vector for p in places(5, seed=1)])
    for where in FILTERS:
        expected = answers(faiss_db, queries, k=8, where=where)
        assert answers(milvus_db, queries, k=8, where=where) == expected, where
        if where is not None and where.sessions == ["s0"]:
            assert 0 < len(expected[0]) < 8  # fewer pass than asked for: all of them come back
    assert all(len(found) == 8 for found in answers(milvus_db, queries, k=8, where=FILTERS[1]))  # N when N exist
    rerank = lambda row, payloads: Reranked(distances=payloads[:, 0].astype(float), yaws=None)  # noqa: E731
    assert answers(milvus_db, queries, k=3, rerank=rerank) == answers(faiss_db, queries, k=3, rerank=rerank)


def test_top_10_among_10k_places_is_the_exact_one(tmp_path):
    """Exact top-10 (numpy) among 10k places: without a filter, with a session filter and with a position filter."""
    rng = np.random.default_rng(3)
    vectors = rng.normal(size=(10_000, DIM)).astype(np.float32)
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    xy = rng.uniform(0, 1000, size=(10_000, 2))
    poses = np.repeat(np.eye(4)[None], len(xy), axis=0)
    poses[:, :2, 3] = xy
    stored = [Place(session=f"s{i % 3}", frame=i, vector=vectors[i], timestamp=float(i), pose=poses[i])
              for i in range(len(vectors))]
    queries = rng.normal(size=(4, DIM)).astype(np.float32)
    queries /= np.linalg.norm(queries, axis=1, keepdims=True)
    with PlaceDatabase.create(tmp_path / "big", ENCODER, milvus_uri=str(tmp_path / "big.db")) as database:
        database.add(stored)
        for where, allowed in ((None, np.ones(len(xy), bool)),
                               (PlaceFilter(sessions=["s1"]), np.arange(len(xy)) % 3 == 1),
                               (PlaceFilter(near=(500.0, 500.0), radius=200.0),
                                np.linalg.norm(xy - 500.0, axis=1) <= 200.0)):
            scores = np.where(allowed, queries @ vectors.T, -np.inf)
            expected = np.argsort(-scores, axis=1)[:, :10]
            found = [[m.place.frame for m in matches] for matches in database.search_batch(queries, k=10, where=where)]
            assert found == expected.tolist(), where


def test_deletes_updates_and_readers(pair):
    faiss_db, milvus_db, tmp_path = pair
    queries = np.stack([p.vector for p in places(4, seed=2)])
    for database in (faiss_db, milvus_db):
        first = database.search_batch(queries, k=1)[0][0].place
        database.delete([first.id])
        database.update(Place(session="s9", frame=999, vector=-queries[1], id=first.id + 1))
    reader = PlaceDatabase.open(tmp_path / "milvus")
    try:
        assert reader.index_kind == "milvus"
        for where in FILTERS:
            assert answers(reader, queries, k=5, where=where) == answers(faiss_db, queries, k=5, where=where)
        milvus_db.add([Place(session="late", frame=0, vector=queries[3])])  # the writer's, seen by the reader
        assert reader.search(queries[3], k=1)[0].place.session == "late"
    finally:
        reader.close()


def test_a_writer_that_died_before_updating_the_collection(pair, monkeypatch):
    faiss_db, milvus_db, tmp_path = pair
    queries = np.stack([p.vector for p in places(3, seed=3)])
    expected = answers(faiss_db, queries, k=5)
    doomed = milvus_db.search(queries[0], k=1)[0].place
    monkeypatch.setattr(MilvusVectors, "catch_up", lambda self, connection, target: None)  # dies after commit
    milvus_db.delete([doomed.id])
    milvus_db.add([Place(session="lost", frame=1, vector=queries[2])])
    reader = PlaceDatabase.open(tmp_path / "milvus")
    try:  # the collection still holds the deleted place: left out, and still five answers
        found = reader.search_batch(queries, k=5)
        assert doomed.id not in [m.place.id for m in found[0]] and all(len(f) == 5 for f in found)
    finally:
        reader.close()
    milvus_db._release()  # the process is gone: no close, no update
    monkeypatch.undo()
    with PlaceDatabase.open(tmp_path / "milvus", writable=True) as writer:  # the next writer replays the rest
        found = answers(writer, queries, k=5)
        assert writer.search(queries[2], k=1)[0].place.session == "lost"
    faiss_db.delete([doomed.id])
    faiss_db.add([Place(session="lost", frame=1, vector=queries[2])])
    assert [[row[1:] for row in rows] for rows in found] == [[row[1:] for row in rows]
                                                            for rows in answers(faiss_db, queries, k=5)]
    assert expected != found


def test_a_snapshot_of_a_milvus_database_restores_embedded(pair):
    faiss_db, milvus_db, tmp_path = pair
    milvus_db.snapshot(tmp_path / "copy")
    restored = PlaceDatabase.restore(tmp_path / "copy", tmp_path / "restored")
    try:
        queries = np.stack([p.vector for p in places(3, seed=4)])
        assert restored.index_kind == "flat" and "index" not in restored.manifest
        assert answers(restored, queries, k=6) == answers(milvus_db, queries, k=6)
    finally:
        restored.close()


def test_bad_milvus_setups_are_refused(tmp_path):
    with pytest.raises(MilvusError, match="cannot create collection"):
        PlaceDatabase.create(tmp_path / "db", ENCODER, milvus_uri="http://127.0.0.1:1")
    assert not (tmp_path / "db").exists()
    database = PlaceDatabase.create(tmp_path / "gone", ENCODER, milvus_uri=str(tmp_path / "m.db"))
    database.add(places(3))
    database.close()
    MilvusVectors(str(tmp_path / "m.db"), database.manifest["index"]["collection"], DIM, True).drop()
    with pytest.raises(MilvusError, match="has no collection .* expected the one this database was created with"):
        PlaceDatabase.open(tmp_path / "gone")


def test_filters_become_milvus_expressions():
    assert expression(None) == ""
    assert expression(PlaceFilter(sessions=["a", 'b"c'], time_range=(1.0, None))) == \
        '(session in ["a", "b\\"c"]) and (timestamp >= 1.0)'
    assert "(x - 2.0) * (x - 2.0) + (y - 3.0) * (y - 3.0) <= 25.0" in expression(PlaceFilter(near=(2, 3), radius=5))


def test_the_service_keeps_a_database_in_milvus(tmp_path):
    from fastapi.testclient import TestClient
    from test_service_support import street_scan

    from lidarplace.service.app import create_app
    from lidarplace.service.auth import create_api_key
    from lidarplace.service.settings import Settings

    key = create_api_key(tmp_path / "var", "tests")
    uri = str(tmp_path / "service-milvus.db")
    with TestClient(create_app(Settings(data=tmp_path / "var", demo=False, milvus_uri=uri)),
                    headers={"x-api-key": key}) as client:
        created = client.post("/v1/databases", json={"name": "m", "encoder": "scancontext", "index": "milvus"})
        assert created.status_code == 201, created.text
        for frame in range(4):
            added = client.post("/v1/databases/m/places", params={"session": "s", "frame": frame},
                                content=street_scan(frame).tobytes(), headers=KITTI_BIN)
            assert added.status_code == 201, added.text
        assert client.get("/v1/databases/m").json()["index_type"] == "milvus"
        found = client.post("/v1/databases/m/query", content=street_scan(2).tobytes(), headers=KITTI_BIN).json()
        assert found["matches"][0]["frame"] == 2
        collection = PlaceDatabase.open(tmp_path / "var/databases/m").manifest["index"]["collection"]
        assert client.delete("/v1/databases/m").status_code == 204
        from pymilvus import MilvusClient

        assert not MilvusClient(uri).has_collection(collection)
    other = create_api_key(tmp_path / "var2", "tests")
    with TestClient(create_app(Settings(data=tmp_path / "var2", demo=False)), headers={"x-api-key": other}) as client:
        refused = client.post("/v1/databases", json={"name": "m", "encoder": "scancontext", "index": "milvus"})
        assert refused.status_code == 422 and "setting milvus_uri" in refused.text


def test_build_command_with_a_milvus_index(tmp_path):
    import json

    from test_service_support import street_scan
    from typer.testing import CliRunner

    from lidarplace.clients.cli import app
    from lidarplace.scans.sequence import write_sequence

    write_sequence(tmp_path / "street", [street_scan(f) for f in range(6)], poses=np.tile(np.eye(4), (6, 1, 1)))
    runner, uri = CliRunner(), str(tmp_path / "cli-milvus.db")
    base = ["build", "--sequence", str(tmp_path / "street"), "--encoder", "scancontext"]
    built = runner.invoke(app, [*base, "--db", str(tmp_path / "db"), "--index", "milvus", "--milvus-uri", uri])
    assert built.exit_code == 0, built.output
    assert json.loads(built.stdout.strip().splitlines()[-1])["places"] == 6
    with PlaceDatabase.open(tmp_path / "db") as database:
        assert database.index_kind == "milvus" and database.search(database.get(3).vector, k=1)[0].place.frame == 2
    for extra, expected in ((["--index", "milvus"], "--index milvus needs --milvus-uri"),
                            (["--milvus-uri", uri], "goes with --index milvus"),
                            (["--index", "hnsw"], "expected faiss or milvus")):
        refused = runner.invoke(app, [*base, "--db", str(tmp_path / "other"), *extra])
        assert refused.exit_code == 2 and expected in refused.output, refused.output
    assert runner.invoke(app, [*base, "--db", str(tmp_path / "faiss")]).exit_code == 0
    refused = runner.invoke(app, [*base, "--db", str(tmp_path / "faiss"), "--index", "milvus", "--milvus-uri", uri])
    assert refused.exit_code == 2 and "keeps its vectors in its own FAISS index" in refused.output


def test_processes_sharing_a_milvus_server_answer_alike(tmp_path):
    """A milvus-lite gRPC server stands in for Milvus standalone: readers in other processes, one writer here."""
    import json
    import socket
    import subprocess
    import sys
    import time

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    server = subprocess.Popen([str(Path(sys.executable).with_name("milvus-lite")), "server", "--data-dir",
                               str(tmp_path / "milvus"), "--host", "127.0.0.1", "--port", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        uri = f"http://127.0.0.1:{port}"
        for _ in range(100):
            with socket.socket() as probe:
                if probe.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.2)
        stored, queries = places(120), np.stack([p.vector for p in places(4, seed=5)])
        with PlaceDatabase.create(tmp_path / "faiss", ENCODER) as faiss_db:
            faiss_db.add(stored)
            expected = answers(faiss_db, queries, k=5, where=FILTERS[1])
        reader = (f"import json, numpy as np; from lidarplace.index import PlaceDatabase, PlaceFilter\n"
                  f"with PlaceDatabase.open({str(tmp_path / 'shared')!r}) as db:\n"
                  f"    found = db.search_batch(np.array({queries.tolist()}, np.float32), k=5, "
                  f"where=PlaceFilter(sessions=['s1', 's2']))\n"
                  f"print(json.dumps([[(m.place.id, m.place.frame, round(m.score, 5)) for m in f] for f in found]))")
        with PlaceDatabase.create(tmp_path / "shared", ENCODER, milvus_uri=uri) as writer:
            writer.add(stored)
            outputs = [subprocess.run([sys.executable, "-c", reader], capture_output=True, text=True, timeout=120)
                       for _ in range(2)]
        for output in outputs:
            assert output.returncode == 0, output.stderr[-2000:]
            assert json.loads(output.stdout.strip().splitlines()[-1]) == [[list(m) for m in f] for f in expected]
    finally:
        server.terminate()
        server.wait(timeout=30)
