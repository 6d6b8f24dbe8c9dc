"""Giving the C heap's free memory back to the operating system.

GTSAM's batch solves and iSAM2's updates allocate and free many small blocks; glibc keeps
what was freed in its heap, so a process's resident memory only grows. The end of a whole
Intel run (13631 pose nodes) climbed from 524 to 614 MB over the final solve's five
Levenberg-Marquardt solves although each needed only ~50 MB while it ran: trimming after
each returned 50-60 MB. Where the C library has no ``malloc_trim`` (not glibc) nothing is
done. No numbers change: only where freed memory lives.

Large blocks (:func:`map_large_blocks`): glibc serves a block of at least its mmap
threshold from its own mapping, returned to the OS when freed, but every such block freed
raises the threshold to the block's size (from 128 KiB up to 32 MiB). After the EKF's
covariance buffer and a few megabyte temporaries had been freed, every later array below
that size came from the heap, among the small blocks that live on (GTSAM's, Python's), and
the holes they left could not be given back: on Intel's first 4000 scans 55 of the heap's
134 MB were free, and the whole log's peak scattered between 529 and 634 MB in runs that
gave the same results. Held at 4 MiB the peak of Intel's first 3000 scans is 291 against
321 MB, as with 128 KiB (292 MB), at 72 000 minor page faults instead of 380 000-570 000:
a block mapped afresh is zeroed page by page. The heap's top is trimmed above twice the
threshold, the ratio glibc's own adjustment keeps.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
M_MMAP_THRESHOLD = -3
LARGE_BLOCK_BYTES = 4 * 1024 * 1024


@functools.lru_cache(maxsize=1)
def _libc():
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name) if name else None
    except OSError:
        return None


def _function(name: str):
    libc = _libc()
    return getattr(libc, name, None) if libc is not None else None


def release_free_heap() -> bool:
    """Return the C heap's free pages to the OS (glibc ``malloc_trim(0)``); False where
    the C library cannot."""
    trim = _function("malloc_trim")
    if trim is None:
        return False
    trim(0)
    return True


def map_large_blocks(threshold: int = LARGE_BLOCK_BYTES) -> bool:
    """Serve every C heap block of at least ``threshold`` bytes from its own mapping for
    the rest of the process, and trim the heap's top above ``2 · threshold`` (glibc
    ``mallopt``, which also stops glibc from raising the threshold after large frees:
    module docstring); False where the C library cannot. Only where memory lives changes,
    never a number."""
    mallopt = _function("mallopt")
    if mallopt is None or _function("malloc_trim") is None:  # not glibc
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, int(threshold))
                and mallopt(M_TRIM_THRESHOLD, 2 * int(threshold)))
