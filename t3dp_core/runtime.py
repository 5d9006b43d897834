"""Process-wide settings for the paths that move large buffers: training steps and the nodes' point clouds.

    tune_allocator()               # training (the default): call once, early; True where it applied
    tune_allocator(NODE)           # every node process and the bag player (t3dp_nodes.runner.run_node)
    release_free_memory()          # malloc_trim(0): every NODE.release_period_s in a node (t3dp_nodes.runner)

**Why the allocator.** With glibc's defaults every block of 128 kB or more that was freed is returned to the OS (an
``munmap``, or a trimmed heap top), so the next block of that size is fresh memory that page-faults and is
zero-filled page by page. Two paths allocate such blocks all the time:

- A stage III step allocates and frees tens of tensors of 4-34 MB (the point encoder's activations over
  B x 2 x 512 points): every step page-faulted and zero-filled hundreds of MB, a third of the step on the 2-core
  dev VM. :data:`TRAINING` keeps them on the heap: 1.4-1.5x stage III samples/s at batch 32 there
  (``t3dp bench train``). The cost: the process keeps up to ~1 GB of freed memory mapped.
- A node taking a 640 x 480 camera cloud (4.9-6.1 MB of CDR: the twin's, the D435i's) goes through three such
  buffers (the DDS sample, the C message, the Python message) for every cloud, also for the two of three clouds
  perception then throttles. With glibc's defaults the cost is bimodal: its dynamic mmap threshold rises to the
  size of the last mmapped block freed, and whether that covers all three buffers depends on the order they were
  freed in. Measured on the 2-core machine, a 30 Hz publisher in another process: 13-26 ms of CPU per cloud taken
  when it does not (35 % of a core and more), ~4-6 ms when it does; 3.6-6.6 ms with :data:`NODE` every time
  (``t3dp bench clouds`` prints every block). What a node keeps is bounded twice: at most 64 MB of freed heap top
  (a dozen clouds), and every ``release_period_s`` (5 s) the free memory of every arena is handed back
  (:func:`release_free_memory`), so a moment with more clouds alive than usual does not stay in the node's
  resident memory (a 10-minute soak showed perception's RSS stepping up by two clouds, 12 MB, and staying there,
  without it). Re-faulting the few blocks in use once per 5 s costs nothing measurable.

No third-party allocator is needed (jemalloc via LD_PRELOAD measured slower for training, and needs a re-exec).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import sys
from dataclasses import dataclass

__all__ = ["AllocatorSettings", "NODE", "TRAINING", "applied_allocator", "release_free_memory", "tune_allocator"]

_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
_MMAP_MAX = 32 * 2**20  # glibc's upper limit of M_MMAP_THRESHOLD on 64-bit


@dataclass(frozen=True)
class AllocatorSettings:
    """glibc malloc thresholds (``mallopt``), in bytes.

    mmap_threshold: blocks at least this large get their own ``mmap`` (and are unmapped when freed) [B, <= 32 MiB].
    trim_threshold: freed memory at the heap top beyond this is returned to the OS [B].
    top_pad: extra heap grown per ``brk`` [B]; None leaves glibc's default (128 kB).
    release_period_s: a process that runs a node calls :func:`release_free_memory` this often [s, steady
        clock]; None: never (training).
    """

    mmap_threshold: int
    trim_threshold: int
    top_pad: int | None = None
    release_period_s: float | None = None

    def __post_init__(self) -> None:
        if not 0 < self.mmap_threshold <= _MMAP_MAX:
            raise ValueError(f"AllocatorSettings.mmap_threshold must be in (0, {_MMAP_MAX}] B, got {self.mmap_threshold}")
        if self.trim_threshold <= 0:
            raise ValueError(f"AllocatorSettings.trim_threshold must be > 0 B, got {self.trim_threshold}")
        if self.top_pad is not None and self.top_pad < 0:
            raise ValueError(f"AllocatorSettings.top_pad must be >= 0 B or None, got {self.top_pad}")
        if self.release_period_s is not None and not self.release_period_s > 0:
            raise ValueError(f"AllocatorSettings.release_period_s must be > 0 s or None, got {self.release_period_s}")


#: Training: stage I-III steps (keeps up to ~1 GB of freed memory; see the module doc).
TRAINING = AllocatorSettings(mmap_threshold=_MMAP_MAX, trim_threshold=2**30, top_pad=256 * 2**20)
#: Node processes: camera clouds of ~5 MB reuse heap blocks; at most 64 MB of freed heap top kept, and the free
#: memory released every 5 s.
NODE = AllocatorSettings(mmap_threshold=_MMAP_MAX, trim_threshold=64 * 2**20, release_period_s=5.0)

_applied: AllocatorSettings | None = None


def applied_allocator() -> AllocatorSettings | None:
    """The settings :func:`tune_allocator` last applied in this process, None if none."""
    return _applied


@functools.cache
def _libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None


def release_free_memory() -> bool:
    """glibc's ``malloc_trim(0)``: the free memory of every arena goes back to the OS (the blocks in use stay).
    True when some was released; False off glibc."""
    trim = getattr(_libc(), "malloc_trim", None)
    return bool(trim(0)) if trim is not None else False


def tune_allocator(settings: AllocatorSettings = TRAINING) -> bool:
    """Set glibc's malloc thresholds to ``settings`` (the module docstring says why); False, and nothing done,
    off glibc. Calling it again with the same settings does nothing; with others, the later ones win (a ``top_pad``
    of None leaves the value in force, which is glibc's default unless an earlier call set one)."""
    global _applied
    if _applied == settings:
        return True
    mallopt = getattr(_libc(), "mallopt", None)  # musl and others have no mallopt
    if mallopt is None:
        return False
    wanted = [(_M_MMAP_THRESHOLD, settings.mmap_threshold), (_M_TRIM_THRESHOLD, settings.trim_threshold)]
    if settings.top_pad is not None:
        wanted.append((_M_TOP_PAD, settings.top_pad))
    ok = all(mallopt(p, v) == 1 for p, v in wanted)
    _applied = settings if ok else None
    return ok
