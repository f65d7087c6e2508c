"""The store keeps what the service acknowledged, atomically, and gives engine state back bit-exact."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest
import torch

from server.store import SceneStore, decode_state, encode_state


def _state(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    rng.normal(size=3)
    gen = torch.Generator().manual_seed(seed)
    torch.randn(2, generator=gen)
    return {
        "latents": [torch.randn(5, 200, generator=gen), torch.randn(5, 200, generator=gen).double()],
        "alive": np.array([True, False, True, True, False]),
        "rng": rng.bit_generator.state,
        "torch_rng": gen.get_state(),
        "frame": {"origin": (0.1, -0.2, 0.3), "voxel_size": 0.01, "shape": (64, 64, 64)},
        "assign": {3: 1, 0: 0},
        "version": np.int64(7),
        "nan": float("nan"),
        "raw": b"\x00\xff",
        "none": None,
    }


def test_state_roundtrip_is_exact() -> None:
    state = _state(3)
    back = decode_state(encode_state(state))
    assert all(torch.equal(a, b) and a.dtype == b.dtype for a, b in zip(state["latents"], back["latents"], strict=True))
    assert np.array_equal(back["alive"], state["alive"]) and back["alive"].dtype == bool
    assert back["rng"] == state["rng"]
    assert torch.equal(back["torch_rng"], state["torch_rng"])
    assert back["frame"] == state["frame"] and isinstance(back["frame"]["origin"], tuple)
    assert back["assign"] == {3: 1, 0: 0}
    assert back["version"] == 7 and isinstance(back["version"], np.int64)
    assert np.isnan(back["nan"]) and back["raw"] == b"\x00\xff" and back["none"] is None
    # the restored generators continue the same streams
    rng = np.random.default_rng()
    rng.bit_generator.state = back["rng"]
    rng0 = np.random.default_rng()
    rng0.bit_generator.state = state["rng"]
    assert rng.normal() == rng0.normal()


def test_state_refuses_arbitrary_objects() -> None:
    with pytest.raises(TypeError):
        encode_state({"x": object()})


def test_scene_lifecycle_and_reopen(tmp_path: Path) -> None:
    path = tmp_path / "s" / "clasp.sqlite3"
    with SceneStore(path) as store:
        assert store.add_scene("a", '{"model":"tiny"}', 0, encode_state(_state(0)))
        assert not store.add_scene("a", '{"model":"other"}', 0, b"x"), "an id is taken once"
        store.record_observation("a", 1, '{"seq":1}', '{"seq":1,"r":1}', 1, encode_state(_state(1)))
        store.record_observation("a", 5, '{"seq":5}', '{"seq":5,"r":5}', 2, encode_state(_state(5)))
        assert store.add_scene("b", "{}", 0, encode_state({}))
    with SceneStore(path) as store:
        assert store.scene_ids() == ["a", "b"]
        a = store.load("a")
        assert a is not None and a.request == '{"model":"tiny"}' and a.version == 2
        assert [(o.seq, o.result) for o in a.observations] == [(1, '{"seq":1,"r":1}'), (5, '{"seq":5,"r":5}')]
        assert decode_state(a.state)["rng"] == _state(5)["rng"]
        assert store.delete_scene("a") and not store.delete_scene("a")
        assert store.load("a") is None
        assert [s.scene_id for s in store.load_all()] == ["b"]
        assert store._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert store._db.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL


def test_the_log_keeps_what_the_last_observations_asked_and_every_result(tmp_path: Path) -> None:
    """Every result stays (a repeat of any applied seq answers with it); only the last requests' bodies do."""
    with SceneStore(tmp_path / "k.sqlite3", keep_requests=2) as store:
        store.add_scene("a", "{}", 0, encode_state({"v": 0}))
        store.add_scene("b", "{}", 0, encode_state({"v": 0}))
        for seq in (1, 2, 4, 7):
            store.record_observation("a", seq, f'{{"seq":{seq}}}', f"r{seq}", seq, encode_state({"v": seq}))
        store.record_observation("b", 1, '{"seq":1}', "r1", 1, encode_state({"v": 1}))
        log = store._db.execute("SELECT scene_id, seq, request FROM observations ORDER BY scene_id, seq").fetchall()
        assert log == [("a", 1, ""), ("a", 2, ""), ("a", 4, '{"seq":4}'), ("a", 7, '{"seq":7}'), ("b", 1, '{"seq":1}')]
        assert [(o.seq, o.result) for o in store.load("a").observations] == [(1, "r1"), (2, "r2"), (4, "r4"), (7, "r7")]
    with SceneStore(tmp_path / "k.sqlite3", keep_requests=1) as store:  # a smaller window trims what is there
        log = store._db.execute("SELECT scene_id, seq, request FROM observations ORDER BY scene_id, seq").fetchall()
        assert log == [("a", 1, ""), ("a", 2, ""), ("a", 4, ""), ("a", 7, '{"seq":7}'), ("b", 1, '{"seq":1}')]


def test_failed_record_leaves_nothing(tmp_path: Path) -> None:
    with SceneStore(tmp_path / "c.sqlite3") as store:
        store.add_scene("a", "{}", 0, encode_state({"v": 0}))
        store.record_observation("a", 1, "{}", "{}", 1, encode_state({"v": 1}))
        with pytest.raises(sqlite3.IntegrityError):
            store.record_observation("a", 1, "{}", "{}", 2, encode_state({"v": 2}))
        with pytest.raises(KeyError):
            store.record_observation("missing", 1, "{}", "{}", 1, b"")
        a = store.load("a")
        assert a is not None and a.version == 1 and decode_state(a.state) == {"v": 1} and len(a.observations) == 1
        assert store.load("missing") is None


class _FullDisk:
    """The store's connection, whose next COMMIT fails as on a full disk (sqlite3.Connection takes no patches)."""

    def __init__(self, db: sqlite3.Connection) -> None:
        self.db, self.armed = db, True

    def execute(self, sql: str, *args: object) -> sqlite3.Cursor:
        if sql == "COMMIT" and self.armed:
            self.armed = False
            raise sqlite3.OperationalError("database or disk is full")
        return self.db.execute(sql, *args)

    def __getattr__(self, name: str) -> object:
        return getattr(self.db, name)


def test_a_failed_commit_is_rolled_back_and_the_store_goes_on(tmp_path: Path) -> None:
    """Left open, the failed transaction made every later BEGIN fail until a restart."""
    with SceneStore(tmp_path / "c.sqlite3") as store:
        store.add_scene("a", "{}", 0, encode_state({"v": 0}))
        store._db = _FullDisk(store._db)
        with pytest.raises(sqlite3.OperationalError, match="full"):
            store.record_observation("a", 1, "{}", "{}", 1, encode_state({"v": 1}))
        store.record_observation("a", 2, "{}", "{}", 1, encode_state({"v": 2}))
        a = store.load("a")
        assert a is not None and [o.seq for o in a.observations] == [2] and decode_state(a.state) == {"v": 2}
        store._db = store._db.db


def test_one_server_per_state_dir(tmp_path: Path) -> None:
    path = tmp_path / "clasp.sqlite3"
    first = SceneStore(path)
    with pytest.raises(RuntimeError, match="in use"):
        SceneStore(path)
    first.close()
    SceneStore(path).close()  # released on close (and by the kernel if the process dies)
