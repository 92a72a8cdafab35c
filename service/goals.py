"""The goal registry: goal images by id, kept in SQLite so they survive a restart.

The same file records each model's active version (and the highest version seen), so a restart
serves what ops last activated (a rollback included) rather than whatever is newest on disk.

The process that serves them owns the file; all goals are also held in memory (they are small, and
every reward request looks one up). Each write gets a new revision, so an embedding cached for an
older image of the same id is never used (embeddings are cached per model version, in registry.py).
"""

from __future__ import annotations

import re
import sqlite3
import threading
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

GOAL_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._:-]{0,127}$")
GOAL_ID_RULE = "1-128 characters of A-Z a-z 0-9 . _ : -, starting with a letter or digit"

SCHEMA = """
CREATE TABLE IF NOT EXISTS goals (
    goal_id    TEXT PRIMARY KEY,
    height     INTEGER NOT NULL,
    width      INTEGER NOT NULL,
    pixels     BLOB NOT NULL,      -- raw uint8 [height, width, 3], C order
    revision   INTEGER NOT NULL,
    updated_at TEXT NOT NULL
)
"""


ACTIVE_SCHEMA = """
CREATE TABLE IF NOT EXISTS active_versions (
    name     TEXT PRIMARY KEY,
    version  INTEGER NOT NULL,     -- the active version
    seen_max INTEGER NOT NULL      -- the highest version present when it was recorded
)
"""


class Goal(NamedTuple):
    goal_id: str
    image: np.ndarray  # uint8 [H, W, 3], read-only
    revision: int
    updated_at: str


def check_goal_id(goal_id: str) -> None:
    if not GOAL_ID.match(goal_id):
        raise ValueError(f"goal_id {goal_id!r} is invalid: use {GOAL_ID_RULE}")


class GoalStore:
    """Goal images by id: SQLite underneath, a dict in front."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        # One connection guarded by a lock: writes are rare, reads come from memory.
        self._db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute(SCHEMA)
        self._db.execute(ACTIVE_SCHEMA)
        self._goals: dict[str, Goal] = {}
        for row in self._db.execute("SELECT goal_id, height, width, pixels, revision, updated_at FROM goals"):
            goal = self._row_to_goal(row)
            self._goals[goal.goal_id] = goal
        self._revision = max((g.revision for g in self._goals.values()), default=0)

    def get(self, goal_id: str) -> Goal | None:
        goal = self._goals.get(goal_id)
        if goal is None:
            # Replicas share the SQLite file: a goal another replica registered is read on first use.
            goal = self._read(goal_id)
        return goal

    def _read(self, goal_id: str) -> Goal | None:
        with self._lock:
            row = self._db.execute(
                "SELECT goal_id, height, width, pixels, revision, updated_at FROM goals WHERE goal_id = ?",
                (goal_id,),
            ).fetchone()
            if row is None:
                return None
            goal = self._row_to_goal(row)
            self._goals[goal_id] = goal
            self._revision = max(self._revision, goal.revision)
        return goal

    @staticmethod
    def _row_to_goal(row: tuple[str, int, int, bytes, int, str]) -> Goal:
        goal_id, h, w, pixels, revision, updated_at = row
        image = np.frombuffer(pixels, dtype=np.uint8).reshape(h, w, 3)
        return Goal(goal_id, image, revision, updated_at)

    def all(self) -> list[Goal]:
        return sorted(self._goals.values(), key=lambda g: g.goal_id)

    def __len__(self) -> int:
        return len(self._goals)

    def put(self, goal_id: str, image: np.ndarray) -> Goal:
        """Store (or replace) a goal image; returns it with its new revision."""
        check_goal_id(goal_id)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
            raise ValueError(f"a goal image must be uint8 [H, W, 3], got {image.dtype} {list(image.shape)}")
        image = np.ascontiguousarray(image).copy()
        image.setflags(write=False)
        with self._lock:
            self._revision += 1
            goal = Goal(goal_id, image, self._revision, time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
            self._db.execute(
                "INSERT OR REPLACE INTO goals VALUES (?, ?, ?, ?, ?, ?)",
                (goal_id, image.shape[0], image.shape[1], image.tobytes(), goal.revision, goal.updated_at),
            )
            self._goals[goal_id] = goal
        return goal

    def delete(self, goal_id: str) -> bool:
        with self._lock:
            found = self._goals.pop(goal_id, None) is not None
            self._db.execute("DELETE FROM goals WHERE goal_id = ?", (goal_id,))
        return found

    def record_active(self, name: str, version: int, seen_max: int) -> None:
        with self._lock:
            self._db.execute(
                "INSERT OR REPLACE INTO active_versions VALUES (?, ?, ?)", (name, version, seen_max)
            )

    def recorded_active(self) -> dict[str, tuple[int, int]]:
        """(active version, highest version seen) per model name, as last recorded."""
        with self._lock:
            rows = self._db.execute("SELECT name, version, seen_max FROM active_versions").fetchall()
        return {name: (int(version), int(seen_max)) for name, version, seen_max in rows}

    def close(self) -> None:
        with self._lock:
            self._db.close()
