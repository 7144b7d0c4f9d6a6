"""The plan's memory cap: a plan that would pass it stops with one line, and only the plan.

Without a cap, a plan too big for the machine (the daemon's Raspberry Pi has 1 to 8 GB)
runs until the kernel's OOM killer picks a process, perhaps the daemon with its printer
link. With it, the planning process's address space is limited (RLIMIT_AS), so the
allocation that would pass the cap fails at once with MemoryError, which the plan turns
into one line naming the cap and what to change. The daemon plans in a child process,
so a plan stopped this way never touches the serial loop.

RLIMIT_AS counts address space, not resident memory, and an interpreter that has loaded
numpy already holds far more of the first (shared libraries, reserved arenas) than of the
second. So the limit is set to the address space held when the cap starts, plus what the
cap leaves beyond the memory resident then, plus ``RESERVE_MB``: the plan may allocate that
much more.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

from .errors import ArxelError

try:
    import resource
except ImportError:  # not on Linux or macOS: no cap, as before
    resource = None  # type: ignore[assignment]

DEFAULT_SHARE = 0.6  # of the machine's memory, when no cap is given
# Address space left beyond the cap for numpy's own small buffers. numpy allocates the
# buffers of some loops with the GIL released and, when that allocation fails, raises
# MemoryError without the GIL: the process dies of a segmentation fault instead of
# stopping with one line. With no room at all, the first allocation past the cap was often
# such a buffer (a 5 MB cap crashed 4 plans of a small box in 10); with 2 MB, none in 50:
# the allocation that passes the cap is then an array's, which fails cleanly.
RESERVE_MB = 2


def _blas_ready() -> None:
    """Let the BLAS take its work buffers now, before any cap.

    OpenBLAS takes them at its first call (one per thread, more once a product is large
    enough to run on several) and, when that allocation fails, prints "Memory allocation
    still failed after 10 retries, giving up" and ends the process with code 1: no
    MemoryError, no one line. A plan's first product under a small cap did that (the daemon's
    capped-plan test, now and then). Taken here, the buffers count in the address space the
    limit starts from. A 120 × 120 product takes enough (after 100 × 100 a later, larger one
    still failed), and its 115 kB arrays stay below glibc's mmap threshold: freed, a larger
    array raises that threshold and so changes where the plan's arrays go (after a 256 × 256
    one, a box that needs more than a 5 MB cap planned within it)."""
    import numpy as np

    a = np.ones((120, 120))
    a @ a


def machine_mb() -> int:
    """The machine's physical memory in MB."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") // 2 ** 20


def default_mb() -> int:
    """The default cap: 60 % of the machine's memory."""
    return int(machine_mb() * DEFAULT_SHARE)


def _status_bytes(key: str) -> int:
    """A size from /proc/self/status (``VmSize``, ``VmRSS``), 0 where there is none."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


@contextmanager
def capped(mb: int, file: str | None, key: str) -> Iterator[None]:
    """Run the block with at most ``mb`` MB of memory; past it, one ArxelError naming ``key``.

    The limit is lifted again when the block ends, before the error is raised, so that
    reporting it has memory to work with.
    """
    if resource is None or not hasattr(resource, "RLIMIT_AS"):
        yield
        return
    _blas_ready()
    old = resource.getrlimit(resource.RLIMIT_AS)
    limit = _status_bytes("VmSize") + max(mb * 2 ** 20 - _status_bytes("VmRSS"), 0) + RESERVE_MB * 2 ** 20
    if old[1] != resource.RLIM_INFINITY:
        limit = min(limit, old[1])
    resource.setrlimit(resource.RLIMIT_AS, (limit, old[1]))
    try:
        yield
    except MemoryError:
        resource.setrlimit(resource.RLIMIT_AS, old)
        raise ArxelError(file, key, f"the plan needs more memory than the {mb} MB it may use",
                         f"raise {key} (this machine has {machine_mb()} MB), or plan fewer arxels: a coarser "
                         "resolution, a smaller scale or fewer fine regions") from None
    finally:
        resource.setrlimit(resource.RLIMIT_AS, old)
