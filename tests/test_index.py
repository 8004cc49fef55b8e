import io
from dataclasses import replace

import numpy as np
import pytest
from conftest import DATA as REAL

from lidarplace.index import (
    DatabaseExistsError,
    DatabaseNotFoundError,
    EncoderMismatchError,
    Place,
    PlaceDatabase,
    PlaceError,
    PlaceFilter,
    ReadOnlyError,
    WriterBusyError,
)
from lidarplace.index import vectors as vector_index
from lidarplace.index.store import decode_array, encode_array
from lidarplace.models.encoder import Reranked, get_encoder
from lidarplace.scans.io import read_scan

DIM = 8
IDENTITY = {"name": "random", "version": "1", "config": {}, "config_hash": "abc", "dim": DIM}


def unit_vectors(count: int, seed: int = 0) -> np.ndarray:
    vectors = np.random.default_rng(seed).normal(size=(count, DIM)).astype(np.float32)
    return vectors / np.linalg.norm(vectors, axis=1, keepdims=True)


def pose_at(x: float, y: float) -> np.ndarray:
    pose = np.eye(4)
    pose[:2, 3] = x, y
    return pose


def places(vectors: np.ndarray, session: str = "s", first_frame: int = 0) -> list[Place]:
    """Frame f sits at (f, 0) and was recorded at time f."""
    return [
        Place(session, first_frame + i, vector, timestamp=float(first_frame + i), pose=pose_at(first_frame + i, 0))
        for i, vector in enumerate(vectors)
    ]


@pytest.fixture
def database(tmp_path):
    with PlaceDatabase.create(tmp_path / "db", IDENTITY) as db:
        yield db


def test_search_matches_brute_force_and_ids_are_stable(database):
    vectors = unit_vectors(60)
    ids = database.add(places(vectors))
    assert ids == list(range(1, 61)) and len(database) == 60
    query = unit_vectors(1, seed=5)[0]
    expected = np.argsort(-(vectors @ query))[:5]
    matches = database.search(query, k=5)
    assert [m.id for m in matches] == [ids[i] for i in expected]
    np.testing.assert_allclose([m.score for m in matches], (vectors @ query)[expected], rtol=1e-5)
    np.testing.assert_allclose([m.distance for m in matches], 1 - (vectors @ query)[expected], rtol=1e-5)
    assert matches[0].place.frame == expected[0] and matches[0].place.pose[0, 3] == expected[0]
    database.delete([ids[0]])
    (new_id,) = database.add(places(vectors[:1], first_frame=100))
    assert new_id == 61  # a deleted id is never handed out again


def test_update_and_delete(database):
    vectors = unit_vectors(10)
    ids = database.add(places(vectors))
    target = unit_vectors(1, seed=9)[0]
    database.update(replace(database.get(ids[3]), vector=target, source="moved.bin"))
    top = database.search(target, k=1)[0]
    assert top.id == ids[3] and top.place.source == "moved.bin" and top.score == pytest.approx(1.0)
    with pytest.raises(PlaceError, match="no places with ids \\[999\\]; nothing was deleted"):
        database.delete([ids[0], 999])
    assert len(database) == 10
    database.delete(ids[:2])
    assert len(database) == 8 and not {m.id for m in database.search(target, k=10)} & set(ids[:2])
    with pytest.raises(PlaceError, match="no place with id 1"):
        database.get(ids[0])
    with pytest.raises(PlaceError, match="no place with id 999"):
        database.update(replace(database.get(ids[5]), id=999))


def test_a_batch_with_a_duplicate_stores_nothing(database):
    database.add(places(unit_vectors(3)))
    batch = places(unit_vectors(3, seed=1), first_frame=2)  # frame 2 is stored already
    with pytest.raises(PlaceError, match="frame 2.* is stored already"):
        database.add(batch)
    assert len(database) == 3 and database.frames("s") == {0, 1, 2}


def test_bad_places_and_queries_are_refused(database):
    with pytest.raises(PlaceError, match=r"shape \(8,\), got shape \(3,\)"):
        database.add([Place("s", 0, np.ones(3, np.float32))])
    with pytest.raises(PlaceError, match="expected an L2-normalised vector, got norm 2"):
        database.add([Place("s", 0, 2 * unit_vectors(1)[0])])
    with pytest.raises(PlaceError, match="4x4 world_T_sensor pose"):
        database.add([Place("s", 0, unit_vectors(1)[0], pose=np.eye(3))])
    with pytest.raises(PlaceError, match=r"shape \(Q, 8\)"):
        database.search(np.ones(4, np.float32))
    with pytest.raises(PlaceError, match="positive integer"):
        database.search(unit_vectors(1)[0], k=0)
    with pytest.raises(PlaceError, match="both near"):
        PlaceFilter(near=(0.0, 0.0))
    with pytest.raises(PlaceError, match="list of session names"):
        PlaceFilter(sessions="s")
    with pytest.raises(PlaceError, match="starts after it ends"):
        PlaceFilter(time_range=(5.0, 1.0))


@pytest.mark.parametrize("exact_limit", [None, 50])
def test_filters_return_n_when_enough_exist(tmp_path, monkeypatch, exact_limit):
    if exact_limit:  # also through IVF, whose probed lists may hold too few allowed places at first
        monkeypatch.setattr(vector_index, "EXACT_LIMIT", exact_limit)
        monkeypatch.setattr(vector_index, "DEFAULT_NPROBE", 1)
    vectors = unit_vectors(300, seed=2)
    with PlaceDatabase.create(tmp_path / "db", IDENTITY) as db:
        db.add(places(vectors[:200], "a") + places(vectors[200:], "b"))
        assert db.index_kind == ("ivf" if exact_limit else "flat")
        query = unit_vectors(1, seed=7)[0]
        scores = vectors @ query
        frames = np.r_[np.arange(200), np.arange(100)]
        sessions = np.array(["a"] * 200 + ["b"] * 100)
        cases = [
            (PlaceFilter(sessions=["b"]), sessions == "b"),
            (PlaceFilter(sessions=["a"], time_range=(10.0, 30.0)), (sessions == "a") & (frames >= 10) & (frames <= 30)),
            (PlaceFilter(near=(50.0, 3.0), radius=5.0), np.abs(frames - 50) <= 4),  # within 5 m of (50, 3)
            (PlaceFilter(time_range=(None, 2.0), sessions=["a", "b"]), frames <= 2),
        ]
        for where, allowed in cases:
            expected = np.flatnonzero(allowed)[np.argsort(-scores[allowed])][:10]
            found = [(m.place.session, m.place.frame) for m in db.search(query, k=10, where=where)]
            if exact_limit:  # approximate: N places, every one allowed
                assert len(found) == len(expected)
                assert set(found) <= set(zip(sessions[allowed], frames[allowed], strict=True))
            else:
                assert found == [(sessions[i], frames[i]) for i in expected]


def test_rerank_hook_orders_by_its_distance_and_reports_yaw(database):
    vectors = unit_vectors(20)
    ids = database.add([replace(p, payload=np.array([i], np.float32)) for i, p in enumerate(places(vectors))])
    seen = []

    def rerank(payloads):
        seen.append(len(payloads))
        return Reranked(distances=payloads[:, 0].astype(np.float64), yaws=-payloads[:, 0].astype(np.float64))

    matches = database.search(vectors[7], k=3, rerank=rerank, candidates=12)
    assert seen == [12]
    candidates = np.argsort(-(vectors @ vectors[7]))[:12]
    assert [m.id for m in matches] == [ids[i] for i in np.sort(candidates)[:3]]
    assert [m.yaw for m in matches] == [-float(i) for i in np.sort(candidates)[:3]]


def test_scancontext_database_finds_the_kitti08_revisit(tmp_path):
    encoder = get_encoder("scancontext")
    names = ["kitti08_pair/001500.bin"] + [f"kitti00/{f:06d}.bin" for f in (94, 95, 198, 199)]
    descriptions = encoder.describe_batch([read_scan(REAL / name).points for name in names])
    with PlaceDatabase.create(tmp_path / "db", encoder) as db:
        db.add([Place("real", i, d.vector, payload=d.payload, source=n)
                for i, (d, n) in enumerate(zip(descriptions, names, strict=True))])
        query = encoder.describe(read_scan(REAL / "kitti08_pair/000720.bin").points)
        (top, *_) = db.search_descriptions(encoder, [query], k=3)[0]
    assert top.place.source == "kitti08_pair/001500.bin"
    assert abs(np.degrees(top.yaw) - 148.7) <= 6.0 and top.distance < 0.3


def test_reopen_rebuilds_a_missing_or_stale_faiss_snapshot(tmp_path):
    path = tmp_path / "db"
    vectors = unit_vectors(40)
    with PlaceDatabase.create(path, IDENTITY) as db:
        db.add(places(vectors[:20]))
    (stale,) = path.glob("vectors-g*.faiss")
    stale_bytes = stale.read_bytes()
    with PlaceDatabase.open(path, writable=True) as db:
        db.add(places(vectors[20:], first_frame=20))
        db.delete([1])
    (current,) = path.glob("vectors-g*.faiss")
    current.unlink()
    stale.write_bytes(stale_bytes)  # the newest snapshot left is two generations behind SQLite
    with PlaceDatabase.open(path) as db:
        assert db.generation == 3 and db._index.ntotal == 39
        assert db.search(vectors[30], k=1)[0].place.frame == 30
        assert all(m.id != 1 for m in db.search(vectors[0], k=39))
    stale.unlink()  # no snapshot at all: everything from SQLite
    with PlaceDatabase.open(path) as db:
        assert db._index.ntotal == 39 and db.search(vectors[30], k=1)[0].place.frame == 30


def test_snapshot_and_restore(tmp_path, database):
    vectors = unit_vectors(30)
    database.add(places(vectors[:20]))
    database.snapshot(tmp_path / "snap")
    database.add(places(vectors[20:], first_frame=20))
    with PlaceDatabase.restore(tmp_path / "snap", tmp_path / "restored") as restored:
        assert len(restored) == 20 and restored.frames("s") == set(range(20))
        assert restored.search(vectors[5], k=1)[0].place.frame == 5
    with pytest.raises(DatabaseExistsError, match="not empty"):
        PlaceDatabase.restore(tmp_path / "snap", tmp_path / "restored")
    with pytest.raises(DatabaseExistsError, match="not empty"):
        database.snapshot(tmp_path / "snap")


def test_opening_errors(tmp_path, database):
    with pytest.raises(DatabaseNotFoundError, match="does not exist"):
        PlaceDatabase.open(tmp_path / "nowhere")
    (tmp_path / "plain").mkdir()
    with pytest.raises(DatabaseNotFoundError, match="not a place database; expected manifest.json"):
        PlaceDatabase.open(tmp_path / "plain")
    with pytest.raises(DatabaseExistsError):
        PlaceDatabase.create(database.path, IDENTITY)
    with pytest.raises(EncoderMismatchError, match="built by encoder 'random'.*not by 'scancontext'"):
        PlaceDatabase.open(database.path, encoder=get_encoder("scancontext"))
    with pytest.raises(WriterBusyError, match="another writer holds the database"):
        PlaceDatabase.open(database.path, writable=True)
    with PlaceDatabase.open(database.path, encoder=IDENTITY) as reader:
        database.add(places(unit_vectors(2)))
        assert [m.place.frame for m in reader.search(unit_vectors(2)[1], k=1)] == [1]  # sees the writer's add
        with pytest.raises(ReadOnlyError, match="opened read-only"):
            reader.add(places(unit_vectors(1), first_frame=5))


def test_scancontext_of_another_config_is_refused(tmp_path):
    PlaceDatabase.create(tmp_path / "db", get_encoder("scancontext")).close()
    PlaceDatabase.open(tmp_path / "db", encoder=get_encoder("scancontext")).close()
    with pytest.raises(EncoderMismatchError, match="config hash"):
        PlaceDatabase.open(tmp_path / "db", encoder=get_encoder("scancontext", mounting_height=1.73))


def test_ivf_index_updates_deletes_and_goes_back_to_exact(tmp_path, monkeypatch):
    monkeypatch.setattr(vector_index, "EXACT_LIMIT", 100)
    vectors = unit_vectors(160, seed=3)
    with PlaceDatabase.create(tmp_path / "db", IDENTITY) as db:
        ids = db.add(places(vectors))
        assert db.index_kind == "ivf"
        target = unit_vectors(1, seed=11)[0]
        db.update(replace(db.get(ids[7]), vector=target))
        assert db.search(target, k=1)[0].id == ids[7]
        db.delete(ids[:40])
        assert db.index_kind == "ivf" and db._index.ntotal == 120  # above half the limit: stays
        assert not {m.id for m in db.search(vectors[0], k=120)} & set(ids[:40])
        assert db.search(target, k=5, where=PlaceFilter(sessions=["elsewhere"])) == []
        db.delete(ids[40:120])
        assert db.index_kind == "flat" and db._index.ntotal == 40
        assert [m.id for m in db.search(vectors[150], k=1)] == [ids[150]]
    with PlaceDatabase.open(tmp_path / "db") as reopened:  # from the snapshot written at close
        assert reopened.index_kind == "flat" and reopened.search(vectors[150], k=1)[0].id == ids[150]


@pytest.mark.parametrize("array", [np.arange(4 * 16 * 96, dtype=np.float16).reshape(4, 16, 96),
                                   np.asfortranarray(np.arange(15.0).reshape(3, 5)),
                                   np.zeros((0, 3), np.float32), np.arange(5, dtype=">i4")])
def test_a_stored_array_comes_back_as_it_was_stored(array):
    """decode_array parses each distinct .npy header once; the array is what np.load would give."""
    blob = encode_array(array)
    decoded = decode_array(blob)
    assert decoded.dtype == array.dtype and decoded.shape == array.shape and np.array_equal(decoded, array)
    assert decoded.flags.writeable and decoded.flags.f_contiguous == np.load(io.BytesIO(blob)).flags.f_contiguous
    with pytest.raises(ValueError):
        decode_array(blob[:-1] if array.size else blob[:20])
