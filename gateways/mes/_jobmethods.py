"""The methods of JobOrderControl and JobOrderResults, mapped onto the jobs service.

Each handler turns its ISA-95 arguments into a call of the JobOrders or JobResults capability
(`JobsPort`), bounded by the server's `_bounded` (gateways/mes/_server.py), and answers with the
ReturnStatus bits of ISA-95 Job Control: GOOD with bit 0, or UNCERTAIN with the refusal's bits
(never BAD: Annex B.2). The caller is the actor the jobs service records. `MesServer` binds them,
after the access and argument checks, and provides what they use of it.

Every method waits for the jobs service as long as the client's request timeout allows, the
transitions too, not only Store: a Call holds back only the later Calls of its own connection
(gateways/mes/_callgate.py), which asked to come after it, and an answer that says what happened
is worth more to an MES than a quick guess it must reconcile. When the wait runs out:

- Store, StoreAndStart: UNCERTAIN with bit 4 (unable to accept), the spec's bit alone. Should
  the jobs service store the job after all, the gateway cancels it at once, as the same actor,
  with the reason recorded (`_withdraw`): the MES, told the job was refused, may route it
  elsewhere, and the cell must not run it too. (A job so withdrawn shows for a moment in
  JobOrderList, with its Cancel event.)
- Update and every other transition: bits 4 and 33 (ours: it may still take effect; follow
  JobOrderList and the status events), since the gateway cannot undo them for the MES.
- RequestJobResponseByJobOrderID/State: bit 4; they change nothing.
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


def _refused(method: str, actor: Actor, problem: isa95.OrderProblem) -> None:
    log.warning(
        "%s refused for %s: %s (ReturnStatus bit 32, invalid request)",
        method,
        actor.person,
        problem.detail,
        extra={"method": method, "field": problem.field_name},
    )


class _JobOrderMethods:
    """The JobOrderControl and JobOrderResults handlers of `MesServer`."""

    if TYPE_CHECKING:
        # What the handlers use of `MesServer`.
        _jobs: JobsPort

        @property
        def nodes(self) -> MesNodes: ...

        def _actor(self) -> Actor: ...

        async def _bounded(
            self,
            what: str,
            call: Coroutine[Any, Any, T],
            undo: Callable[[T], Awaitable[None]] | None = None,
        ) -> T: ...

    async def _transition(
        self,
        what: str,
        call: Coroutine[Any, Any, TransitionResult],
        undo: Callable[[TransitionResult], Awaitable[None]] | None = None,
    ) -> Any:
        try:
            result = await self._bounded(what, call, undo)
        except TimeoutError:
            if undo is not None:  # a late success is undone: the MES was told the truth
                return _answer(isa95.RS_UNABLE_TO_ACCEPT)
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

    def _withdrawal(
        self, actor: Actor, what: str, job_order_id: str
    ) -> Callable[[TransitionResult], Awaitable[None]]:
        """What undoes a Store answered "unable to accept" that the jobs service did after all:
        Cancel, as the same actor, the reason saying why."""

        async def withdraw(result: TransitionResult) -> None:
            if not result.ok:
                return  # refused late: nothing to undo, and the MES was told it failed
            reason = (
                f"{what} was answered 'unable to accept' to the MES (no answer from the jobs "
                "service within the client's request timeout); withdrawn so it does not run "
                "beside a job the MES sends again"
            )
            undone = await self._jobs.control(actor, job_order_id, Transition.CANCEL, reason)
            if undone.ok:
                log.warning("%s: stored after the MES was told it was not; cancelled", what)
            else:
                log.error(
                    "%s: stored after the MES was told it was not, and could not be cancelled: %s",
                    what,
                    undone.detail,
                )

        return withdraw

    # -- JobOrderControl --------------------------------------------------------------------

    async def _submit(self, job_order: Any, comment: Any, start: bool) -> Any:
        method = "StoreAndStart" if start else "Store"
        actor = self._actor()
        order = isa95.order_from_isa95(job_order)
        if isinstance(order, isa95.OrderProblem):
            _refused(method, actor, order)
            return _answer(isa95.RS_INVALID_REQUEST)
        what = f"{method} {order.job_order_id} for {actor.person}"
        return await self._transition(
            what,
            self._jobs.submit(actor, order, start),
            self._withdrawal(actor, what, order.job_order_id),
        )

    async def _update(self, job_order: Any, comment: Any) -> Any:
        actor = self._actor()
        order = isa95.order_from_isa95(job_order)
        if isinstance(order, isa95.OrderProblem):
            _refused("Update", actor, order)
            return _answer(isa95.RS_INVALID_REQUEST)
        return await self._transition(
            f"Update {order.job_order_id} for {actor.person}", self._jobs.update(actor, order)
        )

    def _control_handler(self, transition: Transition) -> Callable[[str, Any], Awaitable[Any]]:
        async def control(job_order_id: str, comment: Any) -> Any:
            actor = self._actor()
            job_order_id = isa95.canonical_id(job_order_id)
            return await self._transition(
                f"{transition.value} {job_order_id} for {actor.person}",
                self._jobs.control(actor, job_order_id, transition, isa95.comment_text(comment)),
            )

        return control

    # -- JobOrderResults --------------------------------------------------------------------

    async def _response_by_id(self, job_order_id: str) -> Any:
        isa95_ns = self.nodes.ns.isa95
        job_order_id = isa95.canonical_id(job_order_id)
        empty = ua.Variant(
            isa95.structure("ISA95JobResponseDataType")(JobOrderID=job_order_id),
            ua.VariantType.ExtensionObject,
        )
        try:
            job = await self._bounded(
                f"RequestJobResponseByJobOrderID {job_order_id}", self._jobs.results(job_order_id)
            )
        except TimeoutError:
            return _answer(isa95.RS_UNABLE_TO_ACCEPT, empty)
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
            return _answer(isa95.RS_UNABLE_TO_ACCEPT, none)
        except CapabilityError as err:
            log.warning("RequestJobResponseByJobOrderState: jobs service unavailable: %s", err)
            return _answer(isa95.RS_UNABLE_TO_ACCEPT, none)
        responses = [
            isa95.response_to_isa95(job, isa95_ns)
            for job in jobs
            if job.state in wanted and not job.removed
        ]
        return _answer(isa95.RS_OK, ua.Variant(responses, ua.VariantType.ExtensionObject))
