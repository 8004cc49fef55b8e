"""glibc's malloc, told to keep the memory of freed tensors for the next ones.

By default glibc serves every block above a dynamic threshold (128 KiB to start) with its own `mmap` and gives
it back to the kernel when freed, and trims the heap's free top above 128 KiB. A forward pass of bspr allocates
and frees dozens of tensors of 1-3 MB (the (1024, 12, 64) neighbourhood features), so each one is faulted in
page by page, zeroed by the kernel, every time. Raising both thresholds keeps those pages in the heap,
which makes encoding faster at the same peak memory (docs/encoders.md, "Speed"). The cost is that a process's
resident memory stays at its peak instead of shrinking after a burst: `LIDARPLACE_KEEP_FREED_MEMORY=0` in the
environment keeps glibc's defaults.

A process-wide setting, so it is made where a process starts, never when a component is built: the command
line's callback (clients/cli.py), the service's startup (service/app.py), the job worker (service/jobs/worker.py),
a Ray encoding worker (index/cluster.py) and the benchmarks that encode.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # mallopt parameters, from glibc's malloc.h
MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc's ceiling for it on 64-bit systems
TRIM_THRESHOLD = 1024 * 1024 * 1024


@functools.cache
def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds for this process (once); False where the C library is not glibc or
    the environment says LIDARPLACE_KEEP_FREED_MEMORY=0."""
    if os.environ.get("LIDARPLACE_KEEP_FREED_MEMORY") == "0":
        return False
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError, TypeError):  # not glibc (musl, macOS), or no C library found
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
