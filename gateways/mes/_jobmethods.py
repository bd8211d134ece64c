"""The methods of JobOrderControl and JobOrderResults, mapped onto the jobs service.

Each handler turns its ISA-95 arguments into a call of the JobOrders or JobResults capability
(`JobsPort`), bounded by the server's `_bounded` (gateways/mes/_server.py), and answers with the
ReturnStatus bits of ISA-95 Job Control: GOOD with bit 0, or UNCERTAIN with the refusal's bits
(never BAD: Annex B.2). The caller is the actor the jobs service records. `MesServer` binds them,
after the access and argument checks, and provides what they use of it.
"""

from __future__ import annotations

import logging
from collections.abc import Awaitable, Callable, Coroutine
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

from asyncua import ua

from cell import Actor, CapabilityError, JobOrder, JobStatus, Transition, TransitionResult
from gateways.mes import _isa95 as isa95
from gateways.mes._addressspace import MesNodes
from gateways.mes._jobfeed import JobFeedPort

log = logging.getLogger(__name__)

T = TypeVar("T")

_TRANSITIONS = {
    "Start": Transition.START,
    "RevokeStart": Transition.REVOKE_START,
    "Pause": Transition.PAUSE,
    "Resume": Transition.RESUME,
    "Stop": Transition.STOP,
    "Abort": Transition.ABORT,
    "Cancel": Transition.CANCEL,
    "Clear": Transition.CLEAR,
}


class JobsPort(JobFeedPort, Protocol):
    """The jobs service as the MES server uses it (JobOrders and JobResults; its list and
    subscription are the job feed's)."""

    async def submit(self, actor: Actor, order: JobOrder, start: bool) -> TransitionResult:
        """Store or StoreAndStart."""
        ...

    async def update(self, actor: Actor, order: JobOrder) -> TransitionResult:
        """Update."""
        ...

    async def control(
        self, actor: Actor, job_order_id: str, transition: Transition, reason: str
    ) -> TransitionResult:
        """Any other transition."""
        ...

    async def results(self, job_order_id: str) -> JobStatus | None:
        """One job's results, cleared ones included."""
        ...

    async def request_fault_reset(self, actor: Actor) -> tuple[TransitionResult, str]:
        """Ask for a robot fault reset behind approval; the result and the approval id."""
        ...


def _uncertain(*outputs: ua.Variant) -> ua.CallMethodResult:
    return ua.CallMethodResult(
        StatusCode=ua.StatusCode(ua.StatusCodes.Uncertain), OutputArguments=list(outputs)
    )


def _status(bits: int) -> ua.Variant:
    return ua.Variant(bits, ua.VariantType.UInt64)


def _answer(bits: int, *outputs: ua.Variant) -> list[ua.Variant] | ua.CallMethodResult:
    """GOOD with ReturnStatus bit 0, or UNCERTAIN with the bits (never BAD: Annex B.2)."""
    if bits == isa95.RS_OK:
        return [*outputs, _status(bits)]
    return _uncertain(*outputs, _status(bits))


class _JobOrderMethods:
    """The JobOrderControl and JobOrderResults handlers of `MesServer`."""

    if TYPE_CHECKING:
        # What the handlers use of `MesServer`.
        _jobs: JobsPort

        @property
        def nodes(self) -> MesNodes: ...

        def _actor(self) -> Actor: ...

        async def _bounded(self, what: str, call: Coroutine[Any, Any, T]) -> T: ...

    async def _transition(self, what: str, call: Coroutine[Any, Any, TransitionResult]) -> Any:
        try:
            result = await self._bounded(what, call)
        except TimeoutError:
            return _answer(isa95.RS_UNABLE_TO_ACCEPT | isa95.RS_NO_ANSWER_IN_TIME)
        except CapabilityError as err:
            log.warning("%s: the jobs service is unavailable: %s", what, err)
            return _answer(isa95.RS_UNABLE_TO_ACCEPT)
        if not result.ok:
            log.info(
                "%s refused: %s",
                what,
                result.detail,
                extra={"refusal": result.refusal.value, "field": result.field_name},
            )
        return _answer(isa95.refusal_bits(result.refusal))

    # -- JobOrderControl --------------------------------------------------------------------

    async def _submit(self, job_order: Any, comment: Any, start: bool) -> Any:
        method = "StoreAndStart" if start else "Store"
        order = isa95.order_from_isa95(job_order)
        if isinstance(order, isa95.OrderProblem):
            log.info("%s refused: %s", method, order.detail, extra={"field": order.field_name})
            return _answer(isa95.RS_INVALID_REQUEST)
        actor = self._actor()
        return await self._transition(
            f"{method} {order.job_order_id}", self._jobs.submit(actor, order, start)
        )

    async def _update(self, job_order: Any, comment: Any) -> Any:
        order = isa95.order_from_isa95(job_order)
        if isinstance(order, isa95.OrderProblem):
            log.info("Update refused: %s", order.detail, extra={"field": order.field_name})
            return _answer(isa95.RS_INVALID_REQUEST)
        return await self._transition(
            f"Update {order.job_order_id}", self._jobs.update(self._actor(), order)
        )

    def _control_handler(self, transition: Transition) -> Callable[[str, Any], Awaitable[Any]]:
        async def control(job_order_id: str, comment: Any) -> Any:
            return await self._transition(
                f"{transition.value} {job_order_id}",
                self._jobs.control(
                    self._actor(), job_order_id, transition, isa95.comment_text(comment)
                ),
            )

        return control

    # -- JobOrderResults --------------------------------------------------------------------

    async def _response_by_id(self, job_order_id: str) -> Any:
        isa95_ns = self.nodes.ns.isa95
        empty = ua.Variant(
            isa95.structure("ISA95JobResponseDataType")(JobOrderID=job_order_id),
            ua.VariantType.ExtensionObject,
        )
        try:
            job = await self._bounded(
                f"RequestJobResponseByJobOrderID {job_order_id}", self._jobs.results(job_order_id)
            )
        except TimeoutError:
            return _answer(isa95.RS_UNABLE_TO_ACCEPT | isa95.RS_NO_ANSWER_IN_TIME, empty)
        except CapabilityError as err:
            log.warning("RequestJobResponseByJobOrderID: the jobs service is unavailable: %s", err)
            return _answer(isa95.RS_UNABLE_TO_ACCEPT, empty)
        if job is None:
            return _answer(isa95.RS_UNKNOWN_ID, empty)
        response = isa95.response_to_isa95(job, isa95_ns)
        return _answer(isa95.RS_OK, ua.Variant(response, ua.VariantType.ExtensionObject))

    async def _responses_by_state(self, states: Any) -> Any:
        isa95_ns = self.nodes.ns.isa95
        none = ua.Variant([], ua.VariantType.ExtensionObject)
        wanted = isa95.states_from_isa95(states or [])
        if wanted is None:
            return _answer(isa95.RS_INVALID_REQUEST, none)
        try:
            jobs = await self._bounded("RequestJobResponseByJobOrderState", self._jobs.list())
        except TimeoutError:
            return _answer(isa95.RS_UNABLE_TO_ACCEPT | isa95.RS_NO_ANSWER_IN_TIME, none)
        except CapabilityError as err:
            log.warning("RequestJobResponseByJobOrderState: jobs service unavailable: %s", err)
            return _answer(isa95.RS_UNABLE_TO_ACCEPT, none)
        responses = [
            isa95.response_to_isa95(job, isa95_ns)
            for job in jobs
            if job.state in wanted and not job.removed
        ]
        return _answer(isa95.RS_OK, ua.Variant(responses, ua.VariantType.ExtensionObject))
