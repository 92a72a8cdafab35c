"""glibc's malloc arenas for the service: one, so that a forward pass on any thread reuses the
activation memory the last pass freed (metric/malloc.py keeps that memory; this makes it shared).

glibc gives threads their own arenas (up to 8 per core). The service runs passes on the batcher's
thread and, inline, on whichever Zenoh worker took the query, so consecutive passes often ran in
different arenas: memory the last pass freed, still warm in cache and mapped, sat in another
arena, and the pass ran 5-15% slower than the same pass repeated on one thread (docs/benchmarks.md,
"The server's pass against the ceiling"). Threads keep their per-thread caches (tcache) for small
blocks, so sharing one arena costs little contention.
"""

from __future__ import annotations

import ctypes
import logging

log = logging.getLogger("dpn.service")

M_ARENA_MAX = -8  # <malloc.h>


def limit_malloc_arenas(count: int) -> bool:
    """At most `count` arenas for threads that allocate from now on; False where this is not glibc
    (nothing changes) or glibc refused."""
    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version  # noqa: B018  (only glibc has it, and mallopt's numbering is glibc's)
    except (OSError, AttributeError):
        return False
    ok = bool(libc.mallopt(M_ARENA_MAX, count))
    if not ok:
        log.warning("mallopt refused M_ARENA_MAX=%d; glibc's default stays", count)
    return ok
