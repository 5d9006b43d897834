"""Process-wide settings for the compute-heavy paths (training).

    tune_allocator()   # call once, early; True where it applied

**Why the allocator.** A stage III step allocates and frees tens of tensors of 4-34 MB (the point encoder's
activations over B x 2 x 512 points). With glibc's defaults each of them is a fresh ``mmap`` or a heap top that
is trimmed and grown again, so every step page-faults and zero-fills hundreds of MB; on the 2-core dev VM that
was a third of the step. Keeping such blocks on the heap (mmap threshold 32 MB, glibc's maximum) and not
returning the heap top to the OS below 1 GB makes freed blocks reusable: 1.4-1.5x stage III samples/s at batch 32
there (``t3dp bench train``). The cost: the process keeps up to ~1 GB of freed memory mapped. No third-party
allocator is needed (jemalloc via LD_PRELOAD measured slower here, and needs a re-exec).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["tune_allocator"]

_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
_MMAP_THRESHOLD = 32 * 2**20  # glibc's upper limit on 64-bit
_TRIM_THRESHOLD = 2**30
_TOP_PAD = 256 * 2**20
_applied = False


def tune_allocator() -> bool:
    """Set glibc's malloc thresholds as the module docstring explains; False (and nothing done) off glibc."""
    global _applied
    if _applied:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and others have no mallopt
        return False
    ok = all(mallopt(p, v) == 1 for p, v in ((_M_MMAP_THRESHOLD, _MMAP_THRESHOLD), (_M_TRIM_THRESHOLD, _TRIM_THRESHOLD),
                                             (_M_TOP_PAD, _TOP_PAD)))
    _applied = ok
    return ok
