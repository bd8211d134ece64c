"""JobOrderControl's CurrentState, written by the job feed for the job in focus."""

from __future__ import annotations

from typing import TYPE_CHECKING

from cell import JobStatus
from gateways.mes._addressspace import MesNodes


class _JobStateWriter:
    """The JobOrderControl state of `MesServer` (the job feed's `show_job_in_focus`)."""

    if TYPE_CHECKING:

        @property
        def nodes(self) -> MesNodes: ...

    async def show_job_in_focus(self, job: JobStatus | None) -> None:
        """Show `job`'s top-level state as JobOrderControl's CurrentState (with its Id and
        Number); with no job order on the list the state machine is not active."""
        machine = self.nodes.job_order_state
        if job is None:
            await machine.show_not_active()
        else:
            await machine.show(job.state.value)
