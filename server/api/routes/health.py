"""Liveness of the API process and its Prometheus metrics; neither needs a token."""

from __future__ import annotations

from fastapi import APIRouter, Response

from pds.server.api.deps import MetricsDep
from pds.server.api.schemas import Health

router = APIRouter(tags=["health"])


@router.get("/healthz")
async def healthz() -> Health:
    """The API process is up (it does not ask any controller)."""
    return Health()


@router.get("/metrics", response_class=Response)
async def metrics(metrics: MetricsDep) -> Response:
    """Prometheus text format: requests per route, latency, failed controller queries."""
    return Response(metrics.render(), media_type=metrics.content_type)
