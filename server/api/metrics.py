"""Prometheus metrics of the API: requests per route, their latency, failed controller queries.

Each app has its own registry (not prometheus_client's global one), so that several apps in one
process, as in the tests, count separately.
"""

from __future__ import annotations

import time

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.exposition import generate_latest
from starlette.types import ASGIApp, Message, Receive, Scope, Send

UNMATCHED_ROUTE = "unmatched"
"""Route label of requests that match no route: one label, whatever paths clients try."""


class ApiMetrics:
    """The API's collectors, in their own registry."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "pds_api_requests",
            "HTTP requests by method, route template and status code",
            ["method", "route", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "pds_api_request_duration_seconds",
            "Time from request to the end of the response [s], by method and route template",
            ["method", "route"],
            registry=self.registry,
        )
        self.gateway_errors = Counter(
            "pds_api_gateway_errors",
            "Controller queries without a usable answer, by verb and kind "
            "(unreachable, timeout, invalid_reply, unsupported_verb)",
            ["verb", "kind"],
            registry=self.registry,
        )
        self.stream_subscribers = Gauge(
            "pds_api_stream_subscribers",
            "WebSockets subscribed to a robot's state stream now",
            registry=self.registry,
        )
        self.stream_dropped = Counter(
            "pds_api_stream_dropped_messages",
            "State-stream messages dropped from the queue of a subscriber too slow to take them",
            registry=self.registry,
        )

    def render(self) -> bytes:
        """The text exposition format."""
        return generate_latest(self.registry)


class MetricsMiddleware:
    """Counts and times every HTTP request, labelled with its route's template.

    A plain ASGI middleware: the router fills `scope["route"]` in place, so the template (e.g.
    `/v1/tasks/{task_id}`) is known once the response is done, and ids never become labels.
    """

    def __init__(self, app: ASGIApp, metrics: ApiMetrics) -> None:
        self._app = app
        self._metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self._app(scope, receive, send)
            return
        started = time.perf_counter()
        status = 500  # what the client gets if the app raises before responding

        async def send_recording_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self._app(scope, receive, send_recording_status)
        finally:
            route = getattr(scope.get("route"), "path", UNMATCHED_ROUTE)
            method = str(scope["method"])
            self._metrics.requests.labels(method, route, str(status)).inc()
            self._metrics.latency.labels(method, route).observe(time.perf_counter() - started)
