"""Typed Python clients of the CLASP belief service (DESIGN §4), with no torch anywhere below this package.

- `BeliefClient` / `AsyncBeliefClient`: HTTP (httpx), sync and async, the same methods;
- `ZenohBeliefClient`: the same methods over Zenoh queryables, plus the robot's pub/sub side
  (`publish_observation`, `subscribe_belief`, `wait_for_belief`).

All three return `shared.schemas` models and raise the `shared.errors` tree; `TransportError` and `ResponseError`
are the client-side additions (see `client.base`).
"""

from client.base import ResponseError, TransportError
from client.http import AsyncBeliefClient, BeliefClient
from client.zenoh_client import BeliefSubscription, NotSupported, ZenohBeliefClient

__all__ = [
    "AsyncBeliefClient",
    "BeliefClient",
    "BeliefSubscription",
    "NotSupported",
    "ResponseError",
    "TransportError",
    "ZenohBeliefClient",
]
