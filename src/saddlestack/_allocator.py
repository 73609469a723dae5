"""The main job keeps the memory it frees (glibc's ``mallopt``), instead of faulting it in afresh.

glibc serves every allocation above 32 MB by its own ``mmap`` and unmaps it when freed, and it
gives the top of its heap back to the system too. The main job allocates and frees gigabytes
(the simulation's and the derivatives' temporaries, the search's grids, cells and Newton
arrays), so each large array is fresh memory, and its first touch is a page fault per page, zeroed by
the kernel (and on a virtual machine that returns freed pages to its host, backed by the host
again). With mmap off (``M_MMAP_MAX`` 0) and no trimming (``M_TRIM_THRESHOLD`` 2³¹ − 1) freed
blocks stay in the heap and the next arrays reuse them.

Measured on ``saddlestack run`` at 9d7747b (Nside 1024, 2 cores, Zen 5 VM), three interleaved pairs: minor
page faults 238-241 k against 341-352 k, system CPU 8.2-8.9 s against 8.0-10.3 s, the critical
points 12.4-13.3 s against 14.4-16.7 s, the whole run 30.7-34.1 s against 33.1-35.5 s; peak
memory 2.91-2.94 GB against 2.75-2.81 GB (what is freed is kept). At Nside 2048 (5', lmax
6000), two interleaved pairs in a noisy hour: 141.7 s (CAMB's 2.5 s included) and 129.0 s
against 122.0 and 134.7 s, system CPU 34.3 and 24.7 s against 27.5 and 36.7 s: no gain there
that the noise shows, and 10.2-10.3 GB of peak memory against 9.3 GB. (After the search's own
arrays were cut, at 5c0de0c: 9.20 GB with this setting, 100.7 s in a fast period.)

``$SADDLESTACK_RETURN_MEMORY=1`` leaves the allocator as it is. Not glibc (macOS, musl):
nothing is done.
"""
from __future__ import annotations

import ctypes
import logging
import os
import platform

log = logging.getLogger(__name__)

#: glibc's ``mallopt`` parameters (``malloc.h``)
M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
#: the largest trim threshold ``mallopt`` takes (an ``int``): a free top of the heap above 2 GB is still returned
KEEP_UP_TO = 2**31 - 1


def keep_freed_memory() -> bool:
    """Make glibc's allocator keep freed memory for reuse in this process; True if it now does."""
    if os.environ.get("SADDLESTACK_RETURN_MEMORY", "") not in ("", "0"):
        return False
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the C library this process runs on
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    ok = mallopt(M_MMAP_MAX, 0) == 1 and mallopt(M_TRIM_THRESHOLD, KEEP_UP_TO) == 1
    log.debug("glibc keeps freed memory: %s", ok)
    return ok
