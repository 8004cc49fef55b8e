import json
import os
import subprocess
import sys

PROBE = """
import json, threading, torch
from lidarplace.service.threads import one_torch_thread_by_default, own_torch_threads
one_torch_thread_by_default()
counts = {}
def work(name, own):
    if own:
        own_torch_threads(2)
    torch.ones(512, 512) @ torch.ones(512, 512)  # parallel work, where torch sets a thread's count if it has not
    counts[name] = torch.get_num_threads()
for name, own in (("encoding", True), ("request", False)):
    thread = threading.Thread(target=work, args=(name, own))
    thread.start()
    thread.join()
work("main", False)
print(json.dumps(counts))
"""


def test_only_the_encoding_thread_runs_torch_on_more_than_one_thread():
    done = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=120, check=True)
    assert json.loads(done.stdout.splitlines()[-1]) == {"encoding": 2, "request": 1, "main": 1}


DEFAULT = """
import json, os
from lidarplace.service.threads import child_environment, set_openmp_defaults
set_openmp_defaults()
import torch
names = ("OMP_NUM_THREADS", "GOMP_SPINCOUNT", "OMP_WAIT_POLICY")
print(json.dumps({"environment": [os.environ.get(name) for name in names], "torch": torch.get_num_threads(),
                  "child": [child_environment().get(name) for name in names]}))
"""


def test_the_service_sets_its_openmp_defaults_before_torch_loads_and_passive_ones_for_its_workers():
    def run(environment):
        done = subprocess.run([sys.executable, "-c", DEFAULT], capture_output=True, text=True, timeout=120,
                              check=True, env=environment)
        return json.loads(done.stdout.splitlines()[-1])

    bare = {key: value for key, value in os.environ.items()
            if key not in ("OMP_NUM_THREADS", "GOMP_SPINCOUNT", "OMP_WAIT_POLICY")}
    assert run(bare) == {"environment": ["1", None, None], "torch": 1, "child": [None, None, "PASSIVE"]}
    assert run({**bare, "OMP_NUM_THREADS": "2", "OMP_WAIT_POLICY": "ACTIVE", "GOMP_SPINCOUNT": "1000"}) == {
        "environment": ["2", "1000", "ACTIVE"], "torch": 2, "child": ["2", "1000", "ACTIVE"]}
