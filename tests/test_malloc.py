"""metric/malloc.py: with it, memory a pass frees stays in the process for the next pass."""

from __future__ import annotations

import subprocess
import sys

import pytest

PROBE = """
import sys, numpy as np
from metric.malloc import keep_freed_memory
def rss_mb():
    return int(open("/proc/self/statm").read().split()[1]) * 4096 / 2**20
took = keep_freed_memory() if sys.argv[1] == "keep" else None
block = np.ones(20 << 20, np.uint8)  # 20 MB, touched: like one pass's activations
held = rss_mb()
del block
print(took, held - rss_mb())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
@pytest.mark.parametrize("mode", ["keep", "default"])
def test_freed_blocks_stay_for_reuse_only_when_asked(mode: str) -> None:
    # A fresh process each: mallopt cannot be undone, and the test process has its own heap history.
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True)
    took, returned_mb = out.stdout.split()
    if mode == "keep":
        assert took == "True"
        assert float(returned_mb) < 2, "the freed 20 MB went back to the kernel"
    else:
        assert float(returned_mb) > 15, "glibc's default should hand a freed 20 MB block back"
