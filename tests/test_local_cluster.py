"""The one-machine scale-out deployment of docker/local-cluster.sh, started as separate processes on loopback:
two service replicas sharing a Ray cluster of two nodes and a milvus-lite server, and the faults they survive
(docs/scale.md, "One machine, separate processes"). Run by `make test-cluster`."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from lidarplace.scans.sequence import open_sequence

pytest.importorskip("ray")
pytest.importorskip("milvus_lite")

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "docker" / "local-cluster.sh"
VENV = Path(sys.executable).parent.parent
ADD_WINDOW_S = 5.0  # docs/scale.md: a place added through one replica is found through the other within this


def free_port(pair: bool = False) -> int:
    """A port free on 127.0.0.1 (with `pair`, the next one too: Ray's client server takes it)."""
    while True:
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
        if not pair:
            return port
        with socket.socket() as probe:
            try:
                probe.bind(("127.0.0.1", port + 1))
                return port
            except OSError:
                continue


class Deployment:
    def __init__(self, folder: Path):
        self.folder = folder
        self.env = {**os.environ, "VENV": str(VENV), "RAY_PORT": str(free_port(pair=True)),
                    "MILVUS_PORT": str(free_port()), "PORT_A": str(free_port()), "PORT_B": str(free_port())}
        self.a = f"http://127.0.0.1:{self.env['PORT_A']}"
        self.b = f"http://127.0.0.1:{self.env['PORT_B']}"

    def script(self, command: str, timeout: float = 240) -> None:
        done = subprocess.run([str(SCRIPT), command, str(self.folder)], env=self.env, capture_output=True, text=True,
                              timeout=timeout)
        assert done.returncode == 0, f"local-cluster.sh {command}: {done.stderr[-3000:]}\n{self.logs()}"

    def logs(self) -> str:
        return "\n".join(f"--- {log.name}\n{log.read_text(errors='replace')[-1500:]}"
                         for log in sorted((self.folder / "logs").glob("*.log")))

    def kill(self, name: str) -> None:
        """SIGKILL to the whole process group of component `name`."""
        os.killpg(int((self.folder / "pids" / name).read_text()), signal.SIGKILL)

    @property
    def key(self) -> dict:
        return {"X-API-Key": (self.folder / "api_key").read_text().strip()}

    @property
    def sequences(self) -> Path:
        return self.folder / "sequences" / "sim"


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cluster")
    simulated = subprocess.run([str(VENV / "bin" / "lidarplace"), "simulate", "--world", "urban", "--seed", "5",
                                "--sessions", "2", "--frames", "20", "--sensor", "vlp16", "--out",
                                str(folder / "sequences" / "sim")], capture_output=True, text=True, timeout=120)
    assert simulated.returncode == 0, simulated.stderr[-2000:]
    deployment = Deployment(folder)
    try:
        deployment.script("start")
        yield deployment
    finally:
        deployment.script("stop", timeout=120)
    left = subprocess.run(["pgrep", "-f", str(folder)], capture_output=True, text=True).stdout.split()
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


def build(client: httpx.Client, deployment: Deployment, database: str, index: str, timeout: float = 120,
          batch_size: int = 2, watch=None) -> dict:
    """Create `database` through replica A and fill it with session 00 by a build job there; `watch(job)` is
    called at each poll."""
    created = client.post(f"{deployment.a}/v1/databases", headers=deployment.key, json={
        "name": database, "encoder": "scancontext", "index": index, "place_scans": False})
    assert created.status_code == 201, created.text
    submitted = client.post(f"{deployment.a}/v1/jobs", headers=deployment.key, json={
        "kind": "build", "params": {"sequence": str(deployment.sequences / "00"), "database": database,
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

    added = client.post(f"{deployment.a}/v1/databases/shared/places", headers=deployment.key,
                        params={"session": "added", "frame": 0, "format": "kitti"}, content=scan(deployment, "01", 5))
    assert added.status_code == 201, added.text
    place, start = added.json()["ids"][0], time.monotonic()
    while query(client, deployment.b, "shared", scan(deployment, "01", 5)).json()["matches"][0]["id"] != place:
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
