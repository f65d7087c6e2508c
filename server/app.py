"""The FastAPI application: `create_app(settings)` wires models, store, service, HTTP and the Zenoh bridge.

Nothing heavy happens at import time: the lifespan loads the networks, opens the store, restores every scene and
starts the Zenoh bridge, and undoes it all in reverse order on shutdown. Uvicorn starts listening only after the
lifespan's startup, so a server that answers at all has its scenes back.
"""

from __future__ import annotations

import json
import logging
import os
import re
import socket
from collections.abc import AsyncIterator
from contextlib import ExitStack, asynccontextmanager
from typing import Any

import anyio.to_thread
from fastapi import FastAPI

from server.http import UpdateTurns, install
from server.metrics import ServiceMetrics
from server.service import BeliefService, Facade
from server.settings import Settings, get_settings
from server.store import SceneStore, check_usable
from shared.errors import InvalidInput

__all__ = ["create_app", "load_models"]

log = logging.getLogger(__name__)

_DESCRIPTION = """Shape beliefs over objects from vision and contact (CLASP, CoRL 2021), per scene a particle
filter over latent shapes. Robots stream observations; planners query samples, occupancy, likelihood and
information gain. Every error body is `{code, message, detail}` with a stable `code`."""


# untrained configs servable by name, so tests and smoke runs need no trained weights
_UNTRAINED = ("tiny",)


def load_models(settings: Settings) -> dict[str, Any]:
    """The networks named in the settings (every shipped one if none are named), on the settings' device."""
    from server import models as registry

    shipped = list(registry.shipped_models(settings.weights_dir))
    names = list(settings.models) or shipped
    if not names:
        raise RuntimeError("no models to serve: none shipped and none named (--models)")
    loaded = {}
    for name in names:
        if name in _UNTRAINED and name not in shipped:
            model = registry.build_untrained("pssnet", name)
            model.net.to(settings.device)
        else:
            try:
                model = registry.load_model(name, settings.weights_dir, device=settings.device)
            except (KeyError, FileNotFoundError, ValueError) as exc:
                raise InvalidInput(f"cannot load model {name!r}: {exc}", code="unknown_model") from exc
        loaded[name] = model
        log.info("loaded model %s", name)
    return loaded


def preflight(settings: Settings) -> None:
    """What would stop the server once its networks have loaded, checked first, as a ValueError of one line:
    inside uvicorn's lifespan the same failure is a traceback in the log, after the wait for the networks."""
    from server import models as registry

    if settings.weights_dir is not None and not settings.weights_dir.is_dir():
        raise ValueError(f"weights directory {settings.weights_dir} is not a directory")
    shipped = registry.shipped_models(settings.weights_dir)
    if not settings.models and not shipped:
        raise ValueError(f"no models in {settings.weights_dir or registry.WEIGHTS_DIR} (*.safetensors + *.json)")
    unknown = [n for n in settings.models if n not in shipped and n not in _UNTRAINED]
    where = "shipped" if settings.weights_dir is None else f"in {settings.weights_dir}"
    if unknown:
        raise ValueError(f"no model {', '.join(unknown)}; {where}: {', '.join(shipped) or 'none'}; untrained: tiny")
    listening = [("HTTP", f"tcp/{settings.host}:{settings.port}")]
    if settings.zenoh_enabled:
        from server.zenoh_bridge import zenoh_config

        endpoints = json.loads(zenoh_config(settings).get_json("listen/endpoints"))  # ValueError: a refused value
        listening += [("Zenoh", e) for e in endpoints] if isinstance(endpoints, list) else []
    for what, endpoint in listening:
        _check_free_port(what, endpoint)
    try:  # last: it makes the directory and its lock file, which a refusal above leaves unmade
        check_usable(settings.store_path)
    except RuntimeError as exc:
        raise ValueError(str(exc)) from None
    except OSError as exc:  # a path it cannot write: exit 1, as every command's
        raise OSError(f"state directory {settings.state_dir}: {exc.strerror or exc}") from None


def _check_free_port(what: str, endpoint: str) -> None:
    """A tcp endpoint that something else already listens on (another server, say) is refused now."""
    m = re.fullmatch(r"tcp/\[?([^\]]*?)\]?:(\d+)", re.split(r"[?#]", endpoint)[0])
    if m is None or int(m.group(2)) == 0:
        return
    host, port = m.group(1), int(m.group(2))
    try:
        socket.create_server((host, port), family=socket.AF_INET6 if ":" in host else socket.AF_INET).close()
    except OSError as exc:
        raise ValueError(f"{what} {endpoint}: {exc.strerror or exc}") from None


def _bridge_class() -> type | None:
    """The Zenoh bridge, if this build has it (the HTTP side works without it)."""
    try:
        from server.zenoh_bridge import ZenohBridge
    except ModuleNotFoundError as exc:
        if exc.name not in ("server.zenoh_bridge", "zenoh"):
            raise
        log.warning("Zenoh bridge unavailable (%s); serving HTTP only", exc)
        return None
    return ZenohBridge


def default_torch_threads(concurrent_updates: int) -> int:
    """The cores this process may use, shared among the updates that project at once: each runs torch's intra-op
    pool, and pools that each take every core oversubscribe the CPU. On this project's 2 cores, beside one other
    busy process, the README example's update took 11.4 s on a server with CLASP_TORCH_THREADS=2 and 4.2 s with 1.
    """
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, cores // concurrent_updates)


def _start(settings: Settings, metrics: ServiceMetrics, stack: ExitStack) -> Facade:
    """Blocking startup, run on a worker thread; everything opened is registered on `stack` for shutdown."""
    import torch

    torch.set_num_threads(settings.torch_threads or default_torch_threads(settings.max_concurrent_updates))
    from server.belief.cache_budget import BUDGET

    BUDGET.limit = settings.decode_cache_bytes
    models = load_models(settings)
    store = stack.enter_context(SceneStore(settings.store_path, keep_requests=settings.observation_log_requests))
    service = BeliefService(settings, models, store, metrics=metrics)
    stack.callback(service.close)
    peers = None
    if settings.zenoh_enabled:
        bridge_cls = _bridge_class()
        if bridge_cls is not None:
            bridge = bridge_cls(service, settings)
            bridge.open()
            stack.callback(bridge.close)
            if isinstance(getattr(bridge, "stats", None), dict):
                metrics.watch_counters("clasp_zenoh", lambda: bridge.stats)
            if getattr(bridge, "session", None) is not None:
                from server.peers import Peers

                peers = Peers(service, bridge.session, settings)  # withdraws restored ids another server holds
                stack.callback(peers.close)  # before the bridge closes the session they share
                bridge.missing_scene = peers.missing_scene
            bridge.serve()  # only now can robots reach the scenes: a withdrawn copy never applies an observation
    return _federated(service, peers)


def _federated(service: BeliefService, peers: Any) -> Facade:
    """What HTTP serves: the local service, asking the other servers on the Zenoh network for their scenes."""
    from server.peers import FederatedService

    return FederatedService(service, peers)


def create_app(settings: Settings | None = None) -> FastAPI:
    """The app for `settings` (the environment's when None); tests pass their own."""
    settings = settings or get_settings()
    metrics = ServiceMetrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        with ExitStack() as stack:
            app.state.updates = UpdateTurns(
                settings.max_concurrent_updates, settings.max_queued_updates, metrics.updates_waiting.set
            )
            app.state.service = await anyio.to_thread.run_sync(_start, settings, metrics, stack)
            try:
                yield
            finally:
                app.state.service = None
                await anyio.to_thread.run_sync(stack.close)

    app = FastAPI(title="CLASP belief service", version="0.1.0", description=_DESCRIPTION, lifespan=lifespan)
    app.state.settings = settings
    app.state.metrics = metrics
    app.state.service = None
    install(app, settings, metrics)
    return app
