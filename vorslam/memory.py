"""Giving the C heap's free memory back to the operating system.

GTSAM's batch solves and iSAM2's updates allocate and free many small blocks; glibc keeps
what was freed in its heap, so a process's resident memory only grows. The end of a whole
Intel run (13631 pose nodes) climbed from 524 to 614 MB over the final solve's five
Levenberg-Marquardt solves although each needed only ~50 MB while it ran: trimming after
each returned 50-60 MB. Where the C library has no ``malloc_trim`` (not glibc) nothing is
done. No numbers change: only where freed memory lives.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools


@functools.lru_cache(maxsize=1)
def _malloc_trim():
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):
        return None


def release_free_heap() -> bool:
    """Return the C heap's free pages to the OS (glibc ``malloc_trim(0)``); False where
    the C library cannot."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
