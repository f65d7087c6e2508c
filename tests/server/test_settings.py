"""Settings come from CLASP_* env with safe loopback defaults; lists accept what people type in shells."""

from __future__ import annotations

import os

import pytest

from server.settings import Settings, get_settings


def test_defaults_are_local_and_bounded(monkeypatch: pytest.MonkeyPatch) -> None:
    for key in list(os.environ):
        if key.startswith("CLASP_"):
            monkeypatch.delenv(key)
    s = Settings()
    assert (s.host, s.zenoh_listen, s.zenoh_connect, s.zenoh_scouting) == (
        "127.0.0.1",
        ["tcp/127.0.0.1:7447"],
        [],
        False,
    )
    assert s.max_body_bytes == 64 * 1024 * 1024 and s.zenoh_prefix == "clasp" and s.token() is None
    assert s.store_path == s.state_dir / "clasp.sqlite3"


def test_env_overrides(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    monkeypatch.setenv("CLASP_API_TOKEN", "s3cret")
    monkeypatch.setenv("CLASP_STATE_DIR", str(tmp_path))
    monkeypatch.setenv("CLASP_MODELS", "aab, mug")
    monkeypatch.setenv("CLASP_ZENOH_CONNECT", '["tcp/10.0.0.1:7447"]')
    monkeypatch.setenv("CLASP_MAX_BODY_BYTES", "1024")
    s = Settings()
    assert s.token() == "s3cret" and "s3cret" not in repr(s), "the token never shows in logs"
    assert (s.state_dir, s.models, s.zenoh_connect, s.max_body_bytes) == (
        tmp_path,
        ["aab", "mug"],
        ["tcp/10.0.0.1:7447"],
        1024,
    )
    assert Settings(models="tiny", api_token="").models == ["tiny"] and Settings(api_token="").token() is None


def test_invalid_values_fail_fast() -> None:
    with pytest.raises(ValueError):
        Settings(port=70000)
    with pytest.raises(ValueError):
        Settings(max_particles=10**6)


def test_get_settings_is_cached() -> None:
    get_settings.cache_clear()
    assert get_settings() is get_settings()
    get_settings.cache_clear()


@pytest.mark.parametrize("variable", ["CLASP_ZENOH_CONFIG", "ZENOH_CONFIG"])
def test_zenoh_config_from_either_variable(monkeypatch: pytest.MonkeyPatch, variable: str) -> None:
    """ZENOH_CONFIG is what Zenoh's own tools read; a compose file may set either."""
    monkeypatch.delenv("CLASP_ZENOH_CONFIG", raising=False)
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    monkeypatch.setenv(variable, "/etc/zenoh.json5")
    settings = Settings()
    assert str(settings.zenoh_config) == "/etc/zenoh.json5"
    assert "zenoh_config" in settings.model_fields_set  # so the file is applied and flags override it
    assert str(Settings(zenoh_config="/x.json5").zenoh_config) == "/x.json5"


def test_clasp_zenoh_config_wins_over_an_empty_or_other_zenoh_config(monkeypatch: pytest.MonkeyPatch) -> None:
    """Compose passes ZENOH_CONFIG to every server, empty unless set: a CLASP_ZENOH_CONFIG added beside it counts."""
    monkeypatch.setenv("CLASP_ZENOH_CONFIG", "/etc/clasp-zenoh/server.json5")
    for other in ("", "/etc/zenoh.json5"):
        monkeypatch.setenv("ZENOH_CONFIG", other)
        assert str(Settings().zenoh_config) == "/etc/clasp-zenoh/server.json5"


def test_torch_threads_default_to_the_cores_shared_among_concurrent_updates(monkeypatch: pytest.MonkeyPatch) -> None:
    """Each concurrent update runs torch's intra-op pool; one pool per update of every core oversubscribes."""
    from server.app import default_torch_threads

    monkeypatch.setattr(os, "sched_getaffinity", lambda _pid: set(range(16)), raising=False)
    assert [default_torch_threads(n) for n in (1, 2, 3, 32)] == [16, 8, 5, 1]
    monkeypatch.setenv("CLASP_TORCH_THREADS", "")  # compose's `${CLASP_TORCH_THREADS:-}` when unset
    assert Settings().torch_threads is None
    monkeypatch.setenv("CLASP_TORCH_THREADS", "3")
    assert Settings().torch_threads == 3
