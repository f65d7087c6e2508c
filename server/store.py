"""The embedded store that makes scenes survive restarts: SQLite under the state directory.

Three tables: ``scenes`` (the creation input, as the JSON the client sent plus the resolved id and seed),
``observations`` (the log: seq, result JSON, and the request JSON of a scene's last `keep_requests`) and
``beliefs`` (the latest engine state of each scene).
An observation and the belief it produced are written in ONE transaction, and the service acknowledges the
observation only after that commit returns; with WAL and ``synchronous=FULL`` a commit that returned survives
``kill -9`` and power loss, so no acknowledged observation is lost and none is half-recorded.

Engine state is encoded by `encode_state` as safetensors (every tensor and array, bit-exact) whose metadata
carries the rest of the tree as tagged JSON. Never pickle: the state directory may be shared or restored from a
backup, and loading it must not be able to run code.
"""

from __future__ import annotations

import fcntl
import json
import sqlite3
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

__all__ = ["SceneStore", "StoredObservation", "StoredScene", "decode_state", "encode_state"]

_SCHEMA_VERSION = 1
_SCHEMA = """
CREATE TABLE IF NOT EXISTS scenes (
    scene_id   TEXT PRIMARY KEY,
    request    TEXT NOT NULL,
    created_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS observations (
    scene_id TEXT NOT NULL REFERENCES scenes(scene_id) ON DELETE CASCADE,
    seq      INTEGER NOT NULL,
    request  TEXT NOT NULL,
    result   TEXT NOT NULL,
    PRIMARY KEY (scene_id, seq)
);
CREATE TABLE IF NOT EXISTS beliefs (
    scene_id TEXT PRIMARY KEY REFERENCES scenes(scene_id) ON DELETE CASCADE,
    version  INTEGER NOT NULL,
    state    BLOB NOT NULL
);
"""


@dataclass(frozen=True)
class StoredObservation:
    """One acknowledged observation's answer (to a repeated seq). What was asked stays in the store, as the scene's
    log, but is not loaded: a restart needs only the answers and the belief."""

    seq: int
    result: str


@dataclass(frozen=True)
class StoredScene:
    """Everything needed to bring a scene back: its creation input, its latest belief, and its log."""

    scene_id: str
    request: str
    version: int
    state: bytes
    observations: list[StoredObservation] = field(default_factory=list)


class SceneStore:
    """Thread-safe access to the SQLite file; one connection, serialized by a lock (writes are short)."""

    def __init__(self, path: Path | str, keep_requests: int | None = None) -> None:
        """`keep_requests`: each scene's log keeps what its last this many observations asked (None: all); older
        entries keep their seq and result, which repeats need. A robot streaming 50 KB observations at 10 Hz
        would otherwise add 40 GB a day, and on a full disk every commit, so every update, fails."""
        self.path = Path(path)
        self.keep_requests = keep_requests
        self._owner: IO[bytes] | None = None
        if str(self.path) != ":memory:":
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._owner = _claim(self.path)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        version = self._db.execute("PRAGMA user_version").fetchone()[0]
        if version not in (0, _SCHEMA_VERSION):
            raise RuntimeError(f"{self.path}: store schema {version}, this server reads {_SCHEMA_VERSION}")
        self._db.executescript(_SCHEMA)
        self._db.execute(f"PRAGMA user_version={_SCHEMA_VERSION}")
        if keep_requests is not None:  # a log written before, or under a larger setting: trimmed once, here
            self._db.execute(
                "UPDATE observations SET request = '' WHERE rowid IN (SELECT rowid FROM (SELECT rowid, request,"
                " ROW_NUMBER() OVER (PARTITION BY scene_id ORDER BY seq DESC) AS newer FROM observations)"
                " WHERE newer > ? AND request != '')",
                (keep_requests,),
            )

    def close(self) -> None:
        """Checkpoint and close; safe to call twice."""
        with self._lock:
            if self._db is not None:
                self._db.close()
                self._db = None  # type: ignore[assignment]
            if self._owner is not None:
                self._owner.close()  # releases the flock
                self._owner = None

    def __enter__(self) -> SceneStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _tx(self) -> _Transaction:
        return _Transaction(self._db)

    def add_scene(self, scene_id: str, request: str, version: int, state: bytes) -> bool:
        """Record a new scene and its initial belief atomically; False if the id is taken (nothing written)."""
        with self._lock, self._tx() as db:
            try:
                db.execute(
                    "INSERT INTO scenes (scene_id, request, created_at) VALUES (?, ?, ?)",
                    (scene_id, request, time.time()),
                )
            except sqlite3.IntegrityError:
                return False
            db.execute("INSERT INTO beliefs (scene_id, version, state) VALUES (?, ?, ?)", (scene_id, version, state))
            return True

    def delete_scene(self, scene_id: str) -> bool:
        """Forget a scene, its log and its belief; False if it was not there."""
        with self._lock, self._tx() as db:
            db.execute("DELETE FROM observations WHERE scene_id = ?", (scene_id,))
            db.execute("DELETE FROM beliefs WHERE scene_id = ?", (scene_id,))
            return db.execute("DELETE FROM scenes WHERE scene_id = ?", (scene_id,)).rowcount > 0

    def record_observation(
        self, scene_id: str, seq: int, request: str, result: str, version: int, state: bytes
    ) -> None:
        """Append to the log and replace the belief in one transaction; raises if the seq is already logged."""
        with self._lock, self._tx() as db:
            updated = db.execute(
                "UPDATE beliefs SET version = ?, state = ? WHERE scene_id = ?", (version, state, scene_id)
            ).rowcount
            if updated != 1:
                raise KeyError(f"scene {scene_id!r} is not in the store")
            db.execute(
                "INSERT INTO observations (scene_id, seq, request, result) VALUES (?, ?, ?, ?)",
                (scene_id, seq, request, result),
            )
            if self.keep_requests is not None:  # seqs only grow, so one entry leaves the window per insert
                db.execute(
                    "UPDATE observations SET request = '' WHERE scene_id = ? AND seq = (SELECT seq FROM observations"
                    " WHERE scene_id = ? ORDER BY seq DESC LIMIT 1 OFFSET ?)",
                    (scene_id, scene_id, self.keep_requests),
                )

    def scene_ids(self) -> list[str]:
        """Every stored scene id, in creation order."""
        with self._lock:
            return [r[0] for r in self._db.execute("SELECT scene_id FROM scenes ORDER BY rowid")]

    def load(self, scene_id: str) -> StoredScene | None:
        """One scene with its belief and log (by increasing seq), or None."""
        with self._lock:
            row = self._db.execute(
                "SELECT s.request, b.version, b.state FROM scenes s JOIN beliefs b USING (scene_id) "
                "WHERE s.scene_id = ?",
                (scene_id,),
            ).fetchone()
            if row is None:
                return None
            log = [
                StoredObservation(seq=r[0], result=r[1])
                for r in self._db.execute(
                    "SELECT seq, result FROM observations WHERE scene_id = ? ORDER BY seq", (scene_id,)
                )
            ]
        return StoredScene(scene_id=scene_id, request=row[0], version=row[1], state=bytes(row[2]), observations=log)

    def load_all(self) -> Iterator[StoredScene]:
        """Every stored scene, one at a time so a large store is not all in memory at once."""
        for scene_id in self.scene_ids():
            scene = self.load(scene_id)
            if scene is not None:
                yield scene


def check_usable(path: Path) -> None:
    """Raise what opening a store at `path` would: RuntimeError when another server holds its state directory,
    OSError when the directory cannot be made or written (a check made before a server loads its networks, so it
    can refuse in one line)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    _claim(path).close()


def _claim(path: Path) -> IO[bytes]:
    """Hold an exclusive lock beside the database for as long as this store is open.

    Two servers on one state directory would each hold their own in-memory scenes and overwrite each other's
    beliefs; the second one refuses to start instead. The kernel drops the lock when the process dies, even by
    kill -9, so a crash never leaves a stale lock behind.
    """
    handle = open(path.with_name(path.name + ".lock"), "ab")  # noqa: SIM115 - held open on purpose
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        raise RuntimeError(f"{path} is in use by another server (state directories are not shared)") from None
    return handle


class _Transaction:
    """BEGIN IMMEDIATE … COMMIT, rolled back on any exception, so a failed write leaves nothing behind."""

    def __init__(self, db: sqlite3.Connection) -> None:
        self.db = db

    def __enter__(self) -> sqlite3.Connection:
        if self.db is None:
            raise RuntimeError("the store is closed")
        self.db.execute("BEGIN IMMEDIATE")
        return self.db

    def __exit__(self, exc_type: type[BaseException] | None, *_: object) -> None:
        if exc_type is not None:
            self.db.execute("ROLLBACK")
            return
        try:
            self.db.execute("COMMIT")
        except sqlite3.Error:  # a full disk, say: the write is not acknowledged, and the next BEGIN must still work
            if self.db.in_transaction:
                self.db.execute("ROLLBACK")
            raise


# --- engine state <-> bytes -----------------------------------------------------------------------------------

_TAG = "__clasp__"


def encode_state(state: Any) -> bytes:
    """A nested engine state (dicts, lists, tuples, scalars, str, bytes, numpy arrays, torch tensors) -> bytes.

    Tensors and arrays go into safetensors under generated names, bit-exact and without pickle; the tree around
    them is JSON with tagged placeholders (so tuples, bytes, non-str keys and numpy scalars come back as they were).
    """
    tensors: dict[str, torch.Tensor] = {}

    def enc(value: Any) -> Any:
        if isinstance(value, torch.Tensor):
            name = f"t{len(tensors)}"
            tensors[name] = value.detach().to("cpu").contiguous().clone()
            return {_TAG: "tensor", "name": name, "device": str(value.device)}
        if isinstance(value, np.ndarray):
            name = f"t{len(tensors)}"
            arr = np.ascontiguousarray(value)
            if arr.dtype.byteorder == ">":
                arr = arr.astype(arr.dtype.newbyteorder("<"))
            tensors[name] = torch.from_numpy(arr.copy())
            return {_TAG: "ndarray", "name": name}
        if isinstance(value, np.generic):
            return {_TAG: "npscalar", "dtype": value.dtype.str, "value": value.item()}
        if isinstance(value, bool | int | float | str) or value is None:
            return value
        if isinstance(value, bytes | bytearray):
            return {_TAG: "bytes", "hex": bytes(value).hex()}
        if isinstance(value, tuple):
            return {_TAG: "tuple", "items": [enc(v) for v in value]}
        if isinstance(value, list):
            return [enc(v) for v in value]
        if isinstance(value, dict):
            if all(isinstance(k, str) and k != _TAG for k in value):
                return {k: enc(v) for k, v in value.items()}
            return {_TAG: "dict", "items": [[enc(k), enc(v)] for k, v in value.items()]}
        raise TypeError(f"cannot store a {type(value).__name__} in a belief state")

    tree = json.dumps(enc(state), separators=(",", ":"))
    return st_save(tensors, metadata={"tree": tree})


def decode_state(blob: bytes) -> Any:
    """The inverse of `encode_state`; tensors come back on the CPU (the engine moves them to its device)."""
    tensors = st_load(blob)
    tree = _metadata(blob)["tree"]

    def dec(value: Any) -> Any:
        if isinstance(value, list):
            return [dec(v) for v in value]
        if not isinstance(value, dict):
            return value
        tag = value.get(_TAG)
        if tag is None:
            return {k: dec(v) for k, v in value.items()}
        if tag == "tensor":
            return tensors[value["name"]]
        if tag == "ndarray":
            return tensors[value["name"]].numpy()
        if tag == "npscalar":
            return np.dtype(value["dtype"]).type(value["value"])
        if tag == "bytes":
            return bytes.fromhex(value["hex"])
        if tag == "tuple":
            return tuple(dec(v) for v in value["items"])
        if tag == "dict":
            return {_hashable(dec(k)): dec(v) for k, v in value["items"]}
        raise ValueError(f"unknown tag {tag!r} in a stored belief state")

    return dec(json.loads(tree))


def _hashable(value: Any) -> Any:
    return tuple(_hashable(v) for v in value) if isinstance(value, list) else value


def _metadata(blob: bytes) -> dict[str, str]:
    """The safetensors header's ``__metadata__`` (8-byte little-endian length, then JSON)."""
    n = int.from_bytes(blob[:8], "little")
    return json.loads(blob[8 : 8 + n]).get("__metadata__", {})
