"""`GET /api/status`: the whole cell at a glance, for the page and for integrators' scripts."""

from __future__ import annotations

from fastapi import APIRouter

from web._console import ConsoleDep
from web._errors import COMMON_RESPONSES
from web._models import StatusOut, status_from

router = APIRouter(prefix="/api", tags=["status"], responses=COMMON_RESPONSES)


@router.get("/status", response_model=StatusOut)
async def read_status(console: ConsoleDep) -> StatusOut:
    """The current safety state, cell status, PLC link and job."""
    # Read the feeds directly rather than the hub so the answer is fresh even without a lifespan.
    return status_from(
        console.safety.latest,
        console.cell.latest,
        console.current_job.latest,
        console.clock.monotonic_ns(),
        confinement=console.hub.confinement,
    )
