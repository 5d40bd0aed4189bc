"""Process helpers shared by the gateway, the worker and the orchestrator."""

from __future__ import annotations

import contextlib
import ctypes
import gc
import signal

__all__ = ["collect_less", "die_with_parent", "reuse_freed_memory"]

_PR_SET_PDEATHSIG = 1
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
#: Blocks below this come from the heap, not a fresh mapping of their own.
MMAP_THRESHOLD_BYTES = 32 << 20
#: Free memory at the top of the heap kept for the next large body, not given back at once.
TRIM_THRESHOLD_BYTES = 128 << 20
#: New objects (those the cycle collector tracks, net of those freed) between two collections
#: of the youngest generation; CPython's default is 700, a few times per call.
YOUNG_COLLECTION_EVERY = 20_000


def die_with_parent(sig: int = signal.SIGTERM) -> None:
    """In a child process: receive ``sig`` when the parent dies, so none is orphaned.
    Linux only; elsewhere a no-op."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(sig))


def reuse_freed_memory() -> None:
    """Tune glibc's allocator for a process that moves large bodies: each block of a few
    hundred KB otherwise gets a fresh ``mmap`` and page-faults in, page by page, every time
    (packing one 720 KB command took 1.3 ms that way on our VM; 0.09 ms from the heap).
    Called at the start of the gateway and of a worker's service process. Where the C library
    is not glibc, a no-op."""
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None)
        libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)
        libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)


def collect_less() -> None:
    """Tune CPython's cycle collector for a process that serves calls, once it has started:
    what exists then (modules, settings, a service's loaded models) is collected once and
    frozen out of every later collection, and the youngest generation is collected every
    ``YOUNG_COLLECTION_EVERY`` new objects instead of every 700. A call makes a few hundred
    short-lived objects, which reference counting frees; collecting every 700 cost 3.7% of
    the gateway's CPU per call on our VM (issue 15). Called by the gateway and a worker's
    service process."""
    gc.collect()
    gc.freeze()
    _, middle, oldest = gc.get_threshold()
    gc.set_threshold(YOUNG_COLLECTION_EVERY, middle, oldest)
