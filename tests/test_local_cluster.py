"""The one-machine scale-out deployment of docker/local-cluster.sh, started as separate processes on loopback:
two service replicas sharing a Ray cluster of two nodes and a milvus-lite server, and the faults they survive
(docs/scale.md, "One machine, separate processes"). Run by `make test-cluster`."""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from lidarplace.clients.local_cluster import LocalCluster
from lidarplace.scans.sequence import open_sequence

pytest.importorskip("ray")
pytest.importorskip("milvus_lite")

VENV = Path(sys.executable).parent.parent
LONG_FRAMES = 200  # the sequence of the build whose Ray node is killed
ADD_WINDOW_S = 5.0  # docs/scale.md: a place added through one replica is found through the other within this


class Deployment(LocalCluster):
    """The deployment with the test's own sequences and requests."""

    @property
    def sequences(self) -> Path:
        return self.folder / "sequences" / "sim"

    def add(self, client: httpx.Client, url: str, database: str, session: str, frame: int, body: bytes):
        return client.post(f"{url}/v1/databases/{database}/places", headers=self.key, content=body,
                           params={"session": session, "frame": frame, "format": "kitti"})

    def top(self, client: httpx.Client, url: str, database: str, body: bytes) -> int:
        return matches_ids(query(client, url, database, body))[0]


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cluster")
    simulated = subprocess.run([str(VENV / "bin" / "lidarplace"), "simulate", "--world", "urban", "--seed", "5",
                                "--sessions", "2", "--frames", "20", "--sensor", "vlp16", "--out",
                                str(folder / "sequences" / "sim")], capture_output=True, text=True, timeout=120)
    assert simulated.returncode == 0, simulated.stderr[-2000:]
    simulated = subprocess.run([str(VENV / "bin" / "lidarplace"), "simulate", "--world", "urban", "--seed", "6",
                                "--sessions", "1", "--frames", str(LONG_FRAMES), "--sensor", "vlp16", "--out",
                                str(folder / "sequences" / "long")], capture_output=True, text=True, timeout=120)
    assert simulated.returncode == 0, simulated.stderr[-2000:]
    deployment = Deployment(folder)
    try:
        deployment.script("start")
        yield deployment
    finally:
        deployment.script("stop", timeout=120)
    left = [pid for marker in (str(folder), f"/tmp/lidarplace-ray-{deployment.env['RAY_PORT']}")
            for pid in subprocess.run(["pgrep", "-f", marker], capture_output=True, text=True).stdout.split()]
    assert not left, f"processes left after stop: {left}"


def scan(deployment: Deployment, session: str, frame: int) -> bytes:
    return np.ascontiguousarray(open_sequence(deployment.sequences / session).read(frame).points,
                                np.float32).tobytes()


def query(client: httpx.Client, url: str, database: str, body: bytes, top_n: int = 5) -> httpx.Response:
    return client.post(f"{url}/v1/databases/{database}/query", params={"top_n": top_n, "format": "kitti"},
                       content=body)


def matches(response: httpx.Response) -> list[tuple]:
    assert response.status_code == 200, response.text
    return [(m["session"], m["frame"], round(m["score"], 5)) for m in response.json()["matches"]]


def matches_ids(response: httpx.Response) -> list[int]:
    assert response.status_code == 200, response.text
    return [m["id"] for m in response.json()["matches"]]


def build(client: httpx.Client, deployment: Deployment, database: str, index: str, timeout: float = 120,
          batch_size: int = 2, watch=None, sequence: str = "sim/00") -> dict:
    """Create `database` through replica A and fill it with `sequence` by a build job there; `watch(job)` is
    called at each poll."""
    created = client.post(f"{deployment.a}/v1/databases", headers=deployment.key, json={
        "name": database, "encoder": "scancontext", "index": index, "place_scans": False})
    assert created.status_code == 201, created.text
    submitted = client.post(f"{deployment.a}/v1/jobs", headers=deployment.key, json={
        "kind": "build", "params": {"sequence": str(deployment.folder / "sequences" / sequence), "database": database,
                                    "batch_size": batch_size, "place_scans": False}})
    assert submitted.status_code == 201, submitted.text
    deadline = time.monotonic() + timeout
    while True:
        job = client.get(f"{deployment.a}/v1/jobs/{submitted.json()['id']}").json()
        if job["state"] not in ("queued", "running"):
            break
        assert time.monotonic() < deadline, f"build job still {job['state']} after {timeout} s: {job}"
        if watch is not None:
            watch(job)
        time.sleep(0.1)
    assert job["state"] == "succeeded", f"{job['error']}\n{deployment.logs()}"
    return job["result"]


def ray_worker_nodes(deployment: Deployment) -> set[str]:
    """The Ray nodes on which an encoding worker (`_Worker` actor) ran, from the cluster's worker logs."""
    logs = Path(f"/tmp/lidarplace-ray-{deployment.env['RAY_PORT']}") / "session_latest" / "logs"
    nodes = set()
    for out in logs.glob("worker-*.out"):
        if ":actor_name:_Worker" in out.read_text(errors="replace"):
            core = logs / f"python-core-worker-{out.stem.split('-')[1]}_{out.stem.split('-')[-1]}.log"
            nodes.update(re.findall(r"node_id=([0-9a-f]+)", core.read_text(errors="replace"))[:1])
    return nodes


def test_replicas_share_the_ray_cluster_and_the_milvus_server(deployment):
    client = httpx.Client(timeout=60)
    result = build(client, deployment, "shared", "milvus")
    assert result["added"] == 20 and result["places"] == 20
    assert len(ray_worker_nodes(deployment)) == 2, "the build's encoders did not run on both Ray nodes"
    listed = {d["name"]: d for d in client.get(f"{deployment.b}/v1/databases").json()}
    assert listed["shared"]["places"] == 20 and listed["shared"]["index_type"] == "milvus"
    assert build(client, deployment, "embedded", "faiss")["added"] == 20  # the same places in FAISS
    for frame in (2, 9, 17):
        body = scan(deployment, "01", frame)
        through_a = matches(query(client, deployment.a, "shared", body))
        assert matches(query(client, deployment.b, "shared", body)) == through_a
        assert matches(query(client, deployment.a, "embedded", body)) == through_a

    added = deployment.add(client, deployment.a, "shared", "added", 0, scan(deployment, "01", 5))
    assert added.status_code == 201, added.text
    place, start = added.json()["ids"][0], time.monotonic()
    while deployment.top(client, deployment.b, "shared", scan(deployment, "01", 5)) != place:
        assert time.monotonic() - start < ADD_WINDOW_S, f"replica B does not find place {place} after {ADD_WINDOW_S} s"
        time.sleep(0.05)

    statuses, stop = [], threading.Event()

    def keep_querying():
        with httpx.Client(timeout=30) as own:
            while not stop.is_set():
                statuses.append(query(own, deployment.b, "shared", scan(deployment, "01", 3)).status_code)

    reader = threading.Thread(target=keep_querying)
    reader.start()
    try:
        time.sleep(0.5)
        deleted = client.delete(f"{deployment.a}/v1/databases/shared", headers=deployment.key)
        assert deleted.status_code == 204, deleted.text
        time.sleep(0.5)
    finally:
        stop.set()
        reader.join(timeout=30)
    assert set(statuses) <= {200, 404} and statuses[-1] == 404 and 200 in statuses, statuses
    assert client.get(f"{deployment.b}/v1/databases/shared").status_code == 404


def test_every_port_of_the_deployment_is_on_loopback(deployment):
    groups = [(deployment.folder / "pids" / name).read_text().strip()
              for name in ("ray-head", "ray-node", "milvus", "replica-a", "replica-b")]
    members = set(subprocess.run(["pgrep", "-g", ",".join(groups)], capture_output=True, text=True).stdout.split())
    listening = subprocess.run(["ss", "-Hltnp"], capture_output=True, text=True, check=True).stdout.splitlines()
    ours = [line.split()[3] for line in listening if set(re.findall(r"pid=(\d+)", line)) & members]
    assert len(ours) >= 8, listening  # GCS, two raylets (two ports each), Milvus, two replicas at least
    assert all(re.match(r"(127\.0\.0\.1|\[::ffff:127\.0\.0\.1\]):\d+$", address) for address in ours), ours


class Traffic:
    """Queries sent to each replica in a loop, each on its own kept-alive connection, until `stop`."""

    def __init__(self, deployment: Deployment, database: str, body: bytes):
        self.answers = {url: [] for url in (deployment.a, deployment.b)}  # (status, Retry-After) of each
        self.dropped: list[str] = []  # transport errors: a connection dropped or a request without an answer
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._run, args=(url, database, body)) for url in self.answers]
        for thread in self._threads:
            thread.start()

    def _run(self, url: str, database: str, body: bytes) -> None:
        with httpx.Client(timeout=30) as client:
            while not self._stop.is_set():
                try:
                    answer = query(client, url, database, body)
                    self.answers[url].append((answer.status_code, answer.headers.get("retry-after")))
                except httpx.TransportError as error:
                    self.dropped.append(f"{url}: {error!r}")
                time.sleep(0.02)

    def wait_for(self, status: int, after: int, timeout: float) -> None:
        """Until every replica answered `status` after its first `after` answers (`after`: a count per url)."""
        deadline = time.monotonic() + timeout
        while not all(status in [code for code, _ in self.answers[url][after[url]:]] for url in self.answers):
            assert time.monotonic() < deadline, f"not every replica answered {status} within {timeout} s"
            time.sleep(0.05)

    def counts(self) -> dict:
        return {url: len(answers) for url, answers in self.answers.items()}

    def stop(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=60)


def test_the_milvus_server_killed_while_both_replicas_answer(deployment):
    client = httpx.Client(timeout=60)
    build(client, deployment, "faults", "milvus")
    acknowledged = {}  # place id -> the frame of session 01 whose scan it holds
    for frame in (4, 12):
        added = deployment.add(client, deployment.a, "faults", "added", frame, scan(deployment, "01", frame))
        assert added.status_code == 201, added.text
        acknowledged[added.json()["ids"][0]] = frame
    traffic = Traffic(deployment, "faults", scan(deployment, "01", 8))
    try:
        traffic.wait_for(200, {url: 0 for url in traffic.answers}, 30)
        deployment.kill("milvus")
        killed = traffic.counts()
        traffic.wait_for(503, killed, 30)
        refused = deployment.add(client, deployment.a, "faults", "added", 15, scan(deployment, "01", 15))
        assert refused.status_code == 503 and refused.headers.get("retry-after"), refused.text
        deployment.script("start-milvus")
        traffic.wait_for(200, traffic.counts(), 60)
        for url in (deployment.a, deployment.b):  # a new collection at once, on a connection of its own
            created = client.post(f"{url}/v1/databases", headers=deployment.key, json={
                "name": "after-restart", "encoder": "scancontext", "index": "milvus", "place_scans": False})
            assert created.status_code == 201, created.text
            assert client.delete(f"{url}/v1/databases/after-restart", headers=deployment.key).status_code == 204
    finally:
        traffic.stop()
    assert not traffic.dropped, traffic.dropped[:5]
    for url, answers in traffic.answers.items():
        assert {code for code, _ in answers} == {200, 503}, (url, answers)
        assert all(retry for code, retry in answers if code == 503), f"a 503 of {url} without Retry-After"
    for url in (deployment.a, deployment.b):
        for place, frame in acknowledged.items():
            assert deployment.top(client, url, "faults", scan(deployment, "01", frame)) == place
    assert client.get(f"{deployment.b}/v1/databases/faults").json()["places"] >= 20 + len(acknowledged)


def test_a_ray_node_killed_in_the_middle_of_a_build(deployment):
    client = httpx.Client(timeout=60)
    killed = []

    def kill_once(job):
        if not killed and 0 < job["progress"] < 0.5:
            deployment.kill("ray-node")
            killed.append(job["progress"])
            deployment.script("start-node")  # a node joins again: the lost worker is restarted on it

    result = build(client, deployment, "long", "faiss", batch_size=1, watch=kill_once, sequence="long/00",
                   timeout=240)
    assert killed, "the build finished before the Ray node could be killed in its middle"
    assert result["added"] == LONG_FRAMES and result["places"] == LONG_FRAMES
    trajectory = client.get(f"{deployment.b}/v1/databases/long/trajectory").json()
    assert sorted(trajectory["frames"]) == list(range(LONG_FRAMES))  # every frame, each stored once


def test_a_replica_killed_during_adds(deployment):
    client = httpx.Client(timeout=60)
    build(client, deployment, "adds", "milvus")
    long = open_sequence(deployment.folder / "sequences" / "long" / "00")
    bodies = [np.ascontiguousarray(long.read(frame).points, np.float32).tobytes() for frame in range(0, 60, 2)]
    acknowledged, lost_with_a = {}, []

    def keep_adding():
        with httpx.Client(timeout=30) as own:
            for number, body in enumerate(bodies):
                try:
                    added = deployment.add(own, deployment.a, "adds", "burst", number, body)
                except httpx.TransportError as error:  # the add in flight when A died: never acknowledged
                    lost_with_a.append(repr(error))
                    return
                assert added.status_code == 201, added.text
                acknowledged[added.json()["ids"][0]] = number

    adding = threading.Thread(target=keep_adding)
    adding.start()
    deadline = time.monotonic() + 60
    while len(acknowledged) < 5:
        assert time.monotonic() < deadline and adding.is_alive(), f"adds through A: {acknowledged}"
        time.sleep(0.02)
    deployment.kill("replica-a")
    adding.join(timeout=60)
    assert lost_with_a and len(acknowledged) < len(bodies), "replica A was killed after its last add"
    after = deployment.add(client, deployment.b, "adds", "after", 0, bodies[-1])  # the next writer: B
    assert after.status_code == 201, after.text
    for place, number in acknowledged.items():
        stored = client.get(f"{deployment.b}/v1/databases/adds/places/{place}").json()
        assert (stored["session"], stored["frame"]) == ("burst", number)
        assert deployment.top(client, deployment.b, "adds", bodies[number]) in {place, after.json()["ids"][0]}
