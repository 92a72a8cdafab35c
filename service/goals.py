"""The goal registry: goal images by id, kept in SQLite so they survive a restart.

The same file records each model's active version (and the highest version seen), so a restart
serves what ops last activated (a rollback included) rather than whatever is newest on disk.

All goals are also held in memory (they are small, and every reward request looks one up).
Replicas may share the file (one host or volume; SQLite over NFS is not safe): before each lookup
`PRAGMA data_version` says whether another connection committed since, and if so the table is
read again, so a goal put, replaced or deleted on one replica is what the others serve next. Each
write gets a new revision, allocated inside the write transaction so that it is unique across
replicas, and an embedding cached for an older image of the same id is never used (embeddings are
cached per model version, in served.py).
"""

from __future__ import annotations

import re
import sqlite3
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np

from service.echo import echo

# Also the OpenAPI `pattern` of every goal id (service/api): written for ECMA and Python alike.
GOAL_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._:-]{0,127}$"
GOAL_ID_MAX = 128
GOAL_ID = re.compile(GOAL_ID_PATTERN)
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


REVISION_SCHEMA = """
CREATE TABLE IF NOT EXISTS goal_revision (
    id   INTEGER PRIMARY KEY CHECK (id = 0),
    last INTEGER NOT NULL          -- the last revision handed out (they are never reused)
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
    # fullmatch: Python's `$` also matches before a final newline, which would let "g\n" through.
    if not GOAL_ID.fullmatch(goal_id):
        raise ValueError(f"goal_id {echo(goal_id)} is invalid: use {GOAL_ID_RULE}")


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
        self._db.execute(REVISION_SCHEMA)
        # Files from before the counter: it starts at their highest revision.
        self._db.execute(
            "INSERT OR IGNORE INTO goal_revision SELECT 0, COALESCE(MAX(revision), 0) FROM goals"
        )
        self._db.execute(ACTIVE_SCHEMA)
        self._goals: dict[str, Goal] = {}
        self._data_version = -1  # never a real one: the first _sync reads the table
        self._counter = -1
        with self._lock:
            self._sync()

    def _sync(self) -> None:
        """Read the goals again if another connection (a replica) changed them since the last look.

        `data_version` moves on any commit by another connection (a replica recording its active
        version too), so the goals are read again only when the change counter moved as well."""
        (data_version,) = self._db.execute("PRAGMA data_version").fetchone()
        if data_version == self._data_version:
            return
        self._data_version = data_version
        counter = self._counter_now()
        if counter != self._counter:
            rows = self._db.execute("SELECT goal_id, height, width, pixels, revision, updated_at FROM goals")
            self._goals = {goal.goal_id: goal for goal in map(self._row_to_goal, rows)}
            self._counter = counter

    def _counter_now(self) -> int:
        (last,) = self._db.execute("SELECT last FROM goal_revision").fetchone()
        return int(last)

    def _write(self, change: Callable[[int], bool]) -> int | None:
        """Run `change(revision)` in one IMMEDIATE transaction (the write lock first, so replicas
        never hand out one revision twice) and, if it changed anything, move the change counter to
        that revision; returns it, or None. Every put and delete moves the counter, and every put's
        revision is its value: never reused, even for an id put again after a delete."""
        self._db.execute("BEGIN IMMEDIATE")
        try:
            before = self._counter_now()
            changed = change(before + 1)
            if changed:
                self._db.execute("UPDATE goal_revision SET last = ?", (before + 1,))
            self._db.execute("COMMIT")
        except BaseException:
            self._db.execute("ROLLBACK")
            raise
        if before != self._counter:  # another replica wrote since our last look: read it all
            self._data_version = -1
            self._sync()
        elif changed:
            self._counter = before + 1
        return before + 1 if changed else None

    def get(self, goal_id: str) -> Goal | None:
        with self._lock:
            self._sync()
            return self._goals.get(goal_id)

    @staticmethod
    def _row_to_goal(row: tuple[str, int, int, bytes, int, str]) -> Goal:
        goal_id, h, w, pixels, revision, updated_at = row
        image = np.frombuffer(pixels, dtype=np.uint8).reshape(h, w, 3)
        return Goal(goal_id, image, revision, updated_at)

    def all(self) -> list[Goal]:
        with self._lock:
            self._sync()
            return sorted(self._goals.values(), key=lambda g: g.goal_id)

    def __len__(self) -> int:
        with self._lock:
            self._sync()
            return len(self._goals)

    def put(self, goal_id: str, image: np.ndarray) -> Goal:
        """Store (or replace) a goal image; returns it with its new revision."""
        check_goal_id(goal_id)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
            raise ValueError(f"a goal image must be uint8 [H, W, 3], got {image.dtype} {list(image.shape)}")
        image = np.ascontiguousarray(image).copy()
        image.setflags(write=False)
        stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        with self._lock:
            goal: Goal | None = None

            def insert(revision: int) -> bool:
                nonlocal goal
                goal = Goal(goal_id, image, revision, stamp)
                row = (goal_id, image.shape[0], image.shape[1], image.tobytes(), goal.revision, stamp)
                self._db.execute("INSERT OR REPLACE INTO goals VALUES (?, ?, ?, ?, ?, ?)", row)
                return True

            self._write(insert)
            assert goal is not None
            self._goals[goal_id] = goal
        return goal

    def delete(self, goal_id: str) -> bool:
        with self._lock:
            changed = self._write(
                lambda _: self._db.execute("DELETE FROM goals WHERE goal_id = ?", (goal_id,)).rowcount > 0
            )
            self._goals.pop(goal_id, None)
        return changed is not None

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
