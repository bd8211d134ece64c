"""The vendor methods of the supervisor object: Stop and RequestFaultReset.

Stop asks the PLC gateway for a normal cycle stop through the `stop` capability (this process
never talks to the PLC) and answers within `STOP_TIMEOUT_S`; a stop that takes longer is not
withdrawn, its outcome is logged. RequestFaultReset only asks the jobs service for a robot fault
reset: a person approves it at the console. `MesServer` binds them, after the access checks.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Coroutine
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

from asyncua import ua

from cell import Actor, CapabilityError, Clock, CommandResult
from gateways.mes._jobmethods import JobsPort

log = logging.getLogger(__name__)

T = TypeVar("T")
STOP_TIMEOUT_S = 0.08


class StopPort(Protocol):
    """The `stop` capability."""

    async def stop(self, actor: Actor, reason: str) -> CommandResult:
        """Ask for a normal cycle stop."""
        ...


class _VendorMethods:
    """The vendor Stop and RequestFaultReset handlers of `MesServer`."""

    if TYPE_CHECKING:
        # What the handlers use of `MesServer`.
        _jobs: JobsPort
        _stop: StopPort
        _clock: Clock
        _late: set[asyncio.Task[Any]]

        def _actor(self) -> Actor: ...

        async def _bounded(self, what: str, call: Coroutine[Any, Any, T]) -> T: ...

        async def _late_answer(self, what: str, task: asyncio.Future[Any]) -> None: ...

    # -- the vendor fault reset request -----------------------------------------------------

    async def _request_fault_reset(self) -> Any:
        """Ask for a robot fault reset; a person approves it at the console."""
        actor = self._actor()
        try:
            result, approval_id = await self._bounded(
                "RequestFaultReset", self._jobs.request_fault_reset(actor)
            )
        except TimeoutError:
            return ua.StatusCode(ua.StatusCodes.BadTimeout)
        except CapabilityError as err:
            log.warning("RequestFaultReset: the jobs service is unavailable: %s", err)
            return ua.StatusCode(ua.StatusCodes.BadCommunicationError)
        log.info(
            "fault reset asked by %s over OPC UA: %s",
            actor.person,
            approval_id or "refused",
            extra={"detail": result.detail},
        )
        return [
            ua.Variant(bool(approval_id), ua.VariantType.Boolean),
            ua.Variant(approval_id, ua.VariantType.String),
            ua.Variant(result.detail, ua.VariantType.String),
        ]

    # -- the vendor Stop --------------------------------------------------------------------

    async def _cell_stop(self) -> Any:
        actor = self._actor()
        task = asyncio.ensure_future(self._stop.stop(actor, "Stop called by the MES over OPC UA"))
        timer = asyncio.ensure_future(self._clock.sleep(STOP_TIMEOUT_S))
        try:
            await asyncio.wait([task, timer], return_when=asyncio.FIRST_COMPLETED)
        finally:
            timer.cancel()
        if not task.done():
            # The stop request is not withdrawn: it goes on, and its outcome is logged.
            watcher = asyncio.ensure_future(self._late_answer("Stop (vendor)", task))
            self._late.add(watcher)
            watcher.add_done_callback(self._late.discard)
            return ua.StatusCode(ua.StatusCodes.BadTimeout)
        try:
            result = task.result()
        except CapabilityError as err:
            log.warning("vendor Stop: the PLC gateway is unavailable: %s", err)
            return ua.StatusCode(ua.StatusCodes.BadCommunicationError)
        log.info(
            "vendor Stop by %s: %s",
            actor.person,
            result.outcome.value,
            extra={"detail": result.detail},
        )
        return [
            ua.Variant(result.accepted, ua.VariantType.Boolean),
            ua.Variant(result.detail or result.outcome.value, ua.VariantType.String),
        ]
