"""Granted capabilities that stay usable across restarts of the services that issue them.

When an issuer dies the launcher cuts the holder's wrapper; calls through it fail (as
`CapabilityError`, which the console answers as 503 and the MES server as a bad status) until the
issuer is back and `keep_fresh` has put a fresh client in place.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any, Generic, TypeVar

from cell._errors import CapabilityError
from cell._runtime import ServiceContext

log = logging.getLogger(__name__)

C = TypeVar("C")
REGRANT_RETRY_S = 0.5


class FreshGrant(Generic[C]):
    """The client of one granted capability, replaced after each revocation."""

    def __init__(self, context: ServiceContext, name: str, make: Callable[[Any], C]) -> None:
        self._context = context
        self._name = name
        self._make = make
        self.client: C = make(context.grants.raw(name))

    async def keep_fresh(self) -> None:
        """Wait for each revocation and swap in a fresh client; runs for the service's life."""
        grants = self._context.grants
        while True:
            await grants.revoked(self._name).wait()
            log.warning("%s revoked; waiting for its service to come back", self._name)
            try:
                self.client = self._make(await grants.regrant(self._name))
            except CapabilityError as err:
                log.warning("regrant of %s failed (%s); trying again", self._name, err)
                await self._context.clock.sleep(REGRANT_RETRY_S)
                continue
            log.info("%s is back", self._name)
