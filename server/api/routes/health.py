"""Liveness of the API process and its Prometheus metrics; neither needs a token."""

from __future__ import annotations

from importlib.metadata import version

from fastapi import APIRouter, Response

from pds.server.api.deps import MetricsDep, SettingsDep
from pds.server.api.schemas import ConfigPublic, Health

router = APIRouter(tags=["health"])


@router.get("/healthz")
async def healthz() -> Health:
    """The API process is up (it does not ask any controller)."""
    return Health()


@router.get("/metrics", response_class=Response)
async def metrics(metrics: MetricsDep) -> Response:
    """Prometheus text format: requests per route, latency, failed controller queries."""
    return Response(metrics.render(), media_type=metrics.content_type)


@router.get("/v1/config")
async def read_config(settings: SettingsDep) -> ConfigPublic:
    """What a dashboard needs: the version, and where the 3-D view is (if any)."""
    return ConfigPublic(version=version("pds"), meshcat_url=settings.meshcat_url)
