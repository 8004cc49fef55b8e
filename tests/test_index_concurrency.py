"""Many readers and one writer, and a writer killed with SIGKILL while it adds a batch."""

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np

from lidarplace.index import Place, PlaceDatabase

DIM = 8
IDENTITY = {"name": "random", "version": "1", "config": {}, "config_hash": "abc", "dim": DIM}
BATCH = 25
KILLS = 3


def batch_of(number: int) -> list[Place]:
    """Batch `number`: frames number*BATCH.., all with the batch's own vector and timestamp."""
    vector = np.random.default_rng(number).normal(size=DIM).astype(np.float32)
    vector /= np.linalg.norm(vector)
    return [Place("w", number * BATCH + i, vector, payload=np.full(3, number, np.float32), timestamp=float(number))
            for i in range(BATCH)]


def assert_whole_batches(matches) -> None:
    by_batch: dict[int, set[int]] = {}
    for match in matches:
        number = int(match.place.timestamp)
        assert np.all(match.place.payload == number)
        by_batch.setdefault(number, set()).add(match.place.frame)
    for number, frames in by_batch.items():
        assert frames == set(range(number * BATCH, (number + 1) * BATCH)), f"torn batch {number}"


def test_threads_never_see_part_of_a_write(tmp_path):
    writer = PlaceDatabase.create(tmp_path / "db", IDENTITY)
    reader = PlaceDatabase.open(tmp_path / "db")  # a second, read-only object, as another process would hold
    done = threading.Event()
    failures, searches = [], []

    def read(database):
        query = batch_of(0)[0].vector
        try:
            while not done.is_set():
                matches = database.search(query, k=10_000)
                assert len(matches) % BATCH == 0
                assert_whole_batches(matches)
                searches.append(len(matches))
        except Exception as error:  # reported by the main thread
            failures.append(error)

    threads = [threading.Thread(target=read, args=(db,)) for db in (writer, reader, reader)]
    for thread in threads:
        thread.start()
    try:
        for number in range(40):
            writer.add(batch_of(number))
            if number % 10 == 9:
                writer.delete([m.id for m in writer.search(batch_of(number - 5)[0].vector, k=BATCH)])
    finally:
        done.set()
        for thread in threads:
            thread.join()
    assert not failures, failures[0]
    assert len(searches) > 10 and len(set(searches)) > 3  # the readers really ran during the writes
    assert len(writer) == 36 * BATCH and len(reader.search(batch_of(0)[0].vector, k=10_000)) == 36 * BATCH
    reader.close()
    writer.close()


CHILD = textwrap.dedent(
    """
    import sys
    from lidarplace.index import PlaceDatabase
    sys.path.insert(0, {tests!r})
    from test_index_concurrency import IDENTITY, batch_of

    path = {path!r}
    try:
        database = PlaceDatabase.open(path, writable=True)
    except FileNotFoundError:
        database = PlaceDatabase.create(path, IDENTITY)
    number = len(database) // {batch}
    while True:
        ids = database.add(batch_of(number))
        # acknowledged, in one write: with PYTHONUNBUFFERED, print's pieces are separate writes a kill can split
        sys.stdout.write(f"{{number}} {{ids[0]}} {{ids[-1]}}\\n")
        sys.stdout.flush()
        if number % 4 == 3:
            database.flush()  # a snapshot may be cut short by the kill too
        number += 1
    """
)


def test_sigkill_during_writes_keeps_every_acknowledged_place_and_no_partial_batch(tmp_path):
    path = str(tmp_path / "db")
    script = CHILD.format(tests=os.path.dirname(__file__), path=path, batch=BATCH)
    acknowledged: list[tuple[int, int, int]] = []
    rng = np.random.default_rng(0)
    for _ in range(KILLS):
        child = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
        wanted = len(acknowledged) + int(rng.integers(3, 8))
        while len(acknowledged) < wanted:
            line = child.stdout.readline()
            assert line, "the writer died before it was killed"
            acknowledged.append(tuple(int(v) for v in line.split()))
        time.sleep(float(rng.uniform(0, 0.02)))  # land somewhere inside the next add or flush
        child.send_signal(signal.SIGKILL)
        child.wait()
        acknowledged.extend(tuple(int(v) for v in line.split()) for line in child.stdout.read().splitlines())
        child.stdout.close()

    with PlaceDatabase.open(path, writable=True) as database:
        stored = len(database)
        assert stored % BATCH == 0
        # a batch may commit and be killed before it says so, once a kill
        assert len(acknowledged) <= stored // BATCH <= len(acknowledged) + KILLS
        for number, first, last in acknowledged:
            assert {database.get(i).frame for i in range(first, last + 1)} == {p.frame for p in batch_of(number)}
        matches = database.search(batch_of(0)[0].vector, k=stored + 10)
        assert len(matches) == stored == database._index.ntotal
        assert_whole_batches(matches)
    assert not list((tmp_path / "db").glob(".vectors-g*.tmp"))  # the next writer's open cleaned up
