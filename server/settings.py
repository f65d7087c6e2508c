"""Server settings, read once from the environment (prefix ``CLASP_``) and overridable by `clasp serve` flags.

Settings are served by the cached `get_settings()` rather than an import-time global, so tests can build their own
`Settings(...)` and hand it to `create_app` without touching the environment. List settings accept JSON
(``CLASP_MODELS='["aab","mug"]'``) or a comma-separated string (``CLASP_MODELS=aab,mug``), because the latter is
what people type in a shell or a compose file.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any

from pydantic import AliasChoices, Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from shared.limits import DEFAULT_MAX_BODY_BYTES, MAX_PARTICLES, MAX_SAMPLES

__all__ = ["Settings", "get_settings"]

StrList = Annotated[list[str], NoDecode]


LOG_LEVELS = ("critical", "error", "warning", "info", "debug", "trace")


class Settings(BaseSettings):
    """Everything the service needs to start; every field has a default that runs a local, loopback-only server."""

    model_config = SettingsConfigDict(env_prefix="CLASP_", env_file=None, extra="ignore")

    # HTTP
    host: str = Field("127.0.0.1", description="HTTP bind address; loopback unless deliberately exposed")
    port: int = Field(8000, ge=0, le=65535, description="HTTP port (0 lets the OS pick)")
    api_token: SecretStr | None = Field(None, description="when set, every /v1 route needs `Bearer <token>`")
    max_body_bytes: int = Field(DEFAULT_MAX_BODY_BYTES, ge=1, description="request bodies above this get 413")
    ssl_certfile: Path | None = Field(None, description="PEM certificate (chain) to serve HTTPS with instead of HTTP")
    ssl_keyfile: Path | None = Field(None, description="PEM private key of ssl_certfile, unless that file holds it")

    # state and models
    state_dir: Path = Field(Path("clasp-state"), description="holds the SQLite store; scenes survive restarts")
    models: StrList = Field(default_factory=list, description="networks to load; empty means every shipped one")
    weights_dir: Path | None = Field(
        None, description="where the networks' *.safetensors + *.json are (e.g. clasp train --output); None: shipped"
    )
    device: str = Field("cpu", description="torch device the networks run on: cpu, cuda[:N], or auto (cuda if any)")
    torch_threads: int | None = Field(
        None,
        ge=1,
        description="torch intra-op threads; None: torch's default split among max_concurrent_updates (at least 1)",
    )

    # per-request work bounds beyond shared.limits (which the schemas enforce already)
    max_scenes: int = Field(256, ge=1, description="scenes held at once; creation beyond it is refused")
    max_particles: int = Field(MAX_PARTICLES, ge=1, le=MAX_PARTICLES, description="num_particles of one scene")
    max_samples: int = Field(MAX_SAMPLES, ge=1, le=MAX_SAMPLES, description="n of one samples request")
    max_projection_steps: int = Field(
        1000, ge=1, description="bound on a scene's projection max_steps and rejuvenate_steps overrides"
    )
    max_concurrent_updates: int = Field(
        2, ge=1, description="updates projecting at once (each holds hundreds of MB of activations); others queue"
    )
    max_queued_updates: int = Field(
        64, ge=0, description="HTTP observations waiting for their turn; one more is refused (503 overloaded)"
    )
    max_update_work: int = Field(
        2_000_000,
        ge=1,
        description="particle-steps (a particle's decode in a projection step or a resample-move) one update may"
        " take; past it the update stops, nothing applied (too_large_request). The evaluation's largest update"
        " took 29,929 (multi, 100 particles)",
    )
    decode_cache_bytes: int = Field(
        2 * 1024**3,
        ge=0,
        description="bytes of decoded shapes all scenes keep between queries (32 KiB a particle and object at 64³);"
        " beyond it the least recently queried are dropped, and decode again when next asked",
    )
    observation_log_requests: int | None = Field(
        1000, ge=0, description="what a scene's last this many observations asked stays in its log; None: all"
    )

    # Zenoh
    zenoh_enabled: bool = Field(True, description="start the Zenoh bridge beside HTTP")
    zenoh_mode: str = Field("peer", description="zenoh session mode: peer (default) or client")
    zenoh_listen: StrList = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"], description="listen endpoints")
    zenoh_connect: StrList = Field(default_factory=list, description="endpoints to connect to (e.g. a router)")
    zenoh_prefix: str = Field("clasp", min_length=1, description="first chunk of every key expression")
    zenoh_scouting: bool = Field(False, description="multicast scouting; off so tests and robots stay on loopback")
    zenoh_config: Path | None = Field(
        None,
        # "zenoh_config" is both the constructor name and, unprefixed, the env ZENOH_CONFIG of Zenoh's own tools;
        # CLASP_ZENOH_CONFIG, the more specific, is read first (compose always passes ZENOH_CONFIG, mostly empty)
        validation_alias=AliasChoices("CLASP_ZENOH_CONFIG", "zenoh_config"),
        description="a zenoh JSON5 config file applied before the flags (env CLASP_ZENOH_CONFIG or ZENOH_CONFIG)",
    )

    # scale-out (server/peers.py)
    public_url: str | None = Field(
        None, description="this server's HTTP URL as other hosts reach it, listed by GET /v1/servers"
    )
    peer_timeout: float = Field(
        2.0, gt=0, le=60, description="seconds a lookup of another server's scene may take before it is 503"
    )

    log_level: str = Field("info", description="uvicorn and service log level")

    @field_validator("models", "zenoh_listen", "zenoh_connect", mode="before")
    @classmethod
    def _split_list(cls, value: Any) -> Any:
        """Accept a JSON list or a comma-separated string, since both are natural in env files."""
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                import json

                return json.loads(text)
            return [part.strip() for part in text.split(",") if part.strip()]
        return value

    @field_validator(
        "zenoh_config",
        "ssl_certfile",
        "ssl_keyfile",
        "weights_dir",
        "torch_threads",
        "observation_log_requests",
        mode="before",
    )
    @classmethod
    def _empty_is_none(cls, value: Any) -> Any:
        """An empty setting (compose's `${ZENOH_CONFIG:-}` when unset) means none: no file, not the current directory;
        torch's threads, not a parse error."""
        return None if isinstance(value, str) and not value.strip() else value

    @field_validator("log_level")
    @classmethod
    def _log_level(cls, value: str) -> str:
        """uvicorn's names; the service's loggers take the same in upper case."""
        if value.lower() not in LOG_LEVELS:
            raise ValueError(f"one of {', '.join(LOG_LEVELS)}, got {value!r}")
        return value.lower()

    @field_validator("device")
    @classmethod
    def _resolve_device(cls, value: str) -> str:
        """'auto' becomes the concrete device here, so the service, its scenes and their saved state name one."""
        from server.models import resolve_device

        return str(resolve_device(value))

    @model_validator(mode="after")
    def _tls_files(self) -> Settings:
        """A key without a certificate, or a file that is not there, would only fail once the models are loaded."""
        if self.ssl_keyfile is not None and self.ssl_certfile is None:
            raise ValueError("ssl_keyfile needs ssl_certfile")
        for name in ("ssl_certfile", "ssl_keyfile"):
            path = getattr(self, name)
            if path is not None and not path.is_file():
                raise ValueError(f"{name}: no file at {path}")
        return self

    @property
    def scheme(self) -> str:
        """What the HTTP API speaks: https when a certificate is given."""
        return "https" if self.ssl_certfile is not None else "http"

    @property
    def store_path(self) -> Path:
        """The SQLite file under the state directory."""
        return self.state_dir / "clasp.sqlite3"

    def token(self) -> str | None:
        """The API token as plain text, or None when auth is off (an empty token also means off)."""
        if self.api_token is None:
            return None
        return self.api_token.get_secret_value() or None


@lru_cache
def get_settings() -> Settings:
    """The process's settings from the environment, read once."""
    return Settings()
