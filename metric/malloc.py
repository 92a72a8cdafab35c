"""glibc malloc settings for processes that run the encoder again and again (service, trainer, bench).

A forward pass allocates and frees megabytes of activations. By default glibc serves large blocks
with fresh `mmap`s and hands the freed top of the heap back to the kernel (its trim and mmap
thresholds start at 128 KiB and only grow as it sees big blocks freed), so pass after pass the
same memory is faulted in again. Keeping freed memory for reuse removed that on the 2-core box:
the `cpu`-preset encoder at batch 64 on 64x64 frames went from 19 to 12.5 ms a pass in fp32 and
from 8.7 to 5.9 ms in bf16 (two torch threads; docs/benchmarks.md, "Memory reuse"). The price is
that a process keeps its peak heap after a burst instead of shrinking back.
"""

from __future__ import annotations

import ctypes
import logging

log = logging.getLogger("dpn.malloc")

M_TRIM_THRESHOLD = -1  # <malloc.h>
M_MMAP_THRESHOLD = -3
# Blocks up to this size come from the heap, never a fresh mmap: glibc's own upper bound for the
# setting on 64-bit (HEAP_MAX_SIZE / 2); a larger value is refused.
MMAP_THRESHOLD = 32 << 20
# Free memory at the top of the heap is returned to the kernel only beyond this.
TRIM_THRESHOLD = 1 << 30


def keep_freed_memory() -> bool:
    """Set glibc's mmap and trim thresholds so freed blocks are reused; False where that is not
    possible (not glibc: macOS, musl), in which case nothing changes."""
    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version  # noqa: B018  (only glibc has it, and mallopt's numbering is glibc's)
    except (OSError, AttributeError):
        return False
    ok = bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    )
    if not ok:
        log.warning("mallopt refused the thresholds; glibc's defaults stay")
    return ok
