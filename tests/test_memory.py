"""vorslam.memory: where freed C heap memory lives (glibc only), checked in a fresh
interpreter against glibc's own accounting (``mallinfo2``)."""

from __future__ import annotations

import ctypes.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from vorslam.memory import map_large_blocks, release_free_heap

ROOT = Path(__file__).resolve().parents[1]

# Bytes glibc has mapped for large blocks while an 8 MiB array lives, after a 24 MiB array
# was freed; with map_large_blocks first when the argument says so. (A fresh interpreter
# each: glibc serves a block from free heap space whatever the threshold says.)
_PROBE = """
import ctypes, json, sys
import numpy as np
from vorslam.memory import map_large_blocks

class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks",
                "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]

libc = ctypes.CDLL(None)
libc.mallinfo2.restype = Info

def mapped_while_eight_mib_live():
    big = np.ones(3 << 20)  # 24 MiB, mapped; freeing it raises glibc's dynamic threshold
    del big
    before = libc.mallinfo2().hblkhd
    block = np.ones(1 << 20)  # 8 MiB, above map_large_blocks' 4 MiB
    grown = libc.mallinfo2().hblkhd - before
    del block
    return grown

ok = map_large_blocks() if sys.argv[1] == "held" else None
print(json.dumps([ok, mapped_while_eight_mib_live()]))
"""


def _glibc() -> bool:
    try:
        return hasattr(ctypes.CDLL(None), "mallinfo2")
    except OSError:
        return False


@pytest.mark.skipif(not _glibc(), reason="glibc >= 2.33 only (mallinfo2)")
def test_large_blocks_stay_mapped_after_a_larger_free() -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT))

    def probe(mode: str) -> list:
        out = subprocess.run([sys.executable, "-c", _PROBE, mode], env=env,
                             capture_output=True, text=True, check=True, timeout=120)
        return json.loads(out.stdout)

    (_, default), (ok, held) = probe("default"), probe("held")
    # glibc's default: after the 24 MiB free the 8 MiB array comes from the heap (the
    # holes vorslam.memory's docstring describes) ...
    assert default == 0
    # ... held at 128 KiB it gets a mapping of its own, given back when freed.
    assert ok is True
    assert held >= 8 << 20


@pytest.mark.skipif(ctypes.util.find_library("c") is None, reason="no C library found")
def test_release_free_heap_reports_glibc() -> None:
    assert release_free_heap() is _glibc()
    assert map_large_blocks() is _glibc()
