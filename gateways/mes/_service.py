"""The MES gateway process, for now: it holds its grants and follows the safety state.

The OPC UA server (Machinery Job Management) arrives with its own issue; this process already
runs with exactly the capabilities of its row, so the authority tests cover it.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import AsyncIterator

from cell import Exports, Feed, SafetySnapshot, ServiceContext, mirror_safety, unknown_safety

log = logging.getLogger(__name__)


@contextlib.asynccontextmanager
async def build(context: ServiceContext) -> AsyncIterator[Exports]:
    """Follow safety; serve nothing over the launcher."""
    safety: Feed[SafetySnapshot] = Feed(unknown_safety())
    context.tasks.create_task(mirror_safety(context.grants, safety, context.clock))
    log.info("MES gateway up; the OPC UA endpoint is not served by this version")
    yield Exports()
