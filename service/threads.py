"""How many OpenMP threads each thread of the service runs torch on: one everywhere, `encode_threads` on the
encoding threads (one of them while a job encodes on this machine, `lidarplace.service.databases`).

libgomp gives every thread that starts parallel work a team of its own, and once the teams of a process hold
more threads than there are CPUs it stops spinning between parallel regions and sleeps instead. So a thread
that encodes after another thread has run torch with two threads takes 2.4-2.8 times as long as the same work
on a process's first thread (`benchmarks/encode_threads.py`, docs/service.md). With one thread everywhere else
no other team exists: with OMP_NUM_THREADS=1 the encoding thread took 0.97 times a main thread's time.

Three settings make that so:
- `OMP_NUM_THREADS=1` in the environment before torch loads (`lidarplace serve` sets it unless it is set
  already): libgomp reads it once, and it is the count of every thread that never set its own, including
  parallel regions that torch starts without its own setting;
- torch's own default, `set_num_threads(1)` (`create_app`), for a process that loaded torch before;
- on each encoding thread, libgomp's `omp_set_num_threads`, which is per thread, where torch's
  `set_num_threads` would also change the count every other thread takes at its first parallel work.
Job workers are processes of their own: they get the environment the service had before it set the default,
with OMP_WAIT_POLICY=PASSIVE. libgomp's spin between parallel regions is left at its default: a short one makes
every parallel region after a pause wake a sleeping thread, which slows the next query (docs/service.md, "Speed").
"""

from __future__ import annotations

import ctypes
import os
import sys
from pathlib import Path

# libgomp reads it once, when torch loads: one thread unless a thread asks for more
OPENMP_DEFAULTS = {"OMP_NUM_THREADS": "1"}
_set_here: set[str] = set()  # the defaults this process set itself


def set_openmp_defaults() -> None:
    """Before torch loads: OPENMP_DEFAULTS where the environment does not say otherwise. Does nothing where
    torch is loaded already (too late for libgomp)."""
    if "torch" in sys.modules:
        return
    for name, value in OPENMP_DEFAULTS.items():
        if name not in os.environ:
            os.environ[name] = value
            _set_here.add(name)


def child_environment() -> dict[str, str]:
    """The environment for a job worker: the service's, less the defaults set here, and OpenMP threads that
    sleep at once when they wait (OMP_WAIT_POLICY=PASSIVE, unless set), so that a build leaves the cores to
    queries."""
    environment = {name: value for name, value in os.environ.items() if name not in _set_here}
    environment.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    return environment


def one_torch_thread_by_default() -> None:
    """Every thread that has not run torch yet runs it on one thread (call before any torch work)."""
    import torch

    torch.set_num_threads(1)


def own_torch_threads(count: int) -> None:
    """This thread runs torch on `count` OpenMP threads; other threads keep theirs."""
    torch = sys.modules.get("torch")
    if torch is None:  # nothing on this thread uses torch
        return
    torch.get_num_threads()  # torch sets a thread's count at its first use: now, before it is raised below
    library = Path(torch.__file__).parent / "lib" / "libgomp.so.1"
    if library.is_file():
        ctypes.CDLL(str(library)).omp_set_num_threads(count)
    if torch.get_num_threads() != count:  # torch runs on another OpenMP: its shared setting is all there is
        torch.set_num_threads(count)
