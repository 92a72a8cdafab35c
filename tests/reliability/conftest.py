"""The reliability suite reuses the service tests' helpers (real uvicorn server, real Zenoh peers)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "service"))
