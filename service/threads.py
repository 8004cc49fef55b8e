"""How many OpenMP threads each thread of the service runs torch on: one everywhere, `encode_threads` on the
encoding threads.

libgomp gives every thread that starts parallel work a team of its own, and once the teams of a process hold
more threads than there are CPUs it stops spinning between parallel regions and sleeps instead. So a thread
that encodes after another thread has run torch with two threads takes 2.8 times as long as the same work on a
process's first thread (`benchmarks/encode_threads.py`; docs/service.md). With one thread everywhere else no
other team exists, and the encoding thread is as fast as a main thread.

Three settings make that so:
- `OMP_NUM_THREADS=1` in the environment before torch loads (`lidarplace serve` sets it unless it is set
  already): libgomp reads it once, and it is the count of every thread that never set its own, including
  parallel regions that torch starts without its own setting;
- torch's own default, `set_num_threads(1)` (`create_app`), for a process that loaded torch before;
- on each encoding thread, libgomp's `omp_set_num_threads`, which is per thread, where torch's
  `set_num_threads` would also change the count every other thread takes at its first parallel work.
Job workers are processes of their own and get the environment the service had before it set the default.
"""

from __future__ import annotations

import ctypes
import os
import sys
from pathlib import Path

OPENMP_THREADS = "OMP_NUM_THREADS"
_set_here = False  # whether this process set OPENMP_THREADS itself


def one_openmp_thread_by_default() -> None:
    """Before torch loads: every thread runs OpenMP on one thread unless it asks for more. Does nothing where
    torch is loaded already (too late for libgomp) or the environment says otherwise."""
    global _set_here
    if "torch" not in sys.modules and OPENMP_THREADS not in os.environ:
        os.environ[OPENMP_THREADS] = "1"
        _set_here = True


def child_environment() -> dict[str, str]:
    """The environment for a worker process: the service's, less the default set here."""
    environment = dict(os.environ)
    if _set_here:
        environment.pop(OPENMP_THREADS, None)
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
