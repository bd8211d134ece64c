"""The runner's connection to one cell: the console's sessions and event stream, the mock's
control socket, the MES client when a drill needs it, all feeding one `Recorder`."""

from __future__ import annotations

import asyncio
import tempfile
from collections.abc import Callable
from pathlib import Path
from types import TracebackType

from drills._cellproc import CellHandle
from drills._mesclient import MesClient
from drills._observe import Clock, Recorder, SystemClock
from drills._observe_console import ConsoleObserver, Sessions
from drills._observe_mock import MockControl, MockObserver

CONNECT_TIMEOUT_S = 15.0


class CellLink:
    """Observers and hands on one cell, for as long as the runner uses it."""

    def __init__(
        self, cell: CellHandle, pki_dir: Path | None = None, clock: Clock | None = None
    ) -> None:
        # `pki_dir` None: the MES client's key lives in a temporary folder of its own, never in
        # the report folder (a private key must not travel with a report).
        self.cell = cell
        self.recorder = Recorder(clock or SystemClock())
        self.sessions = Sessions(cell.url)
        control = cell.endpoints.get("mockplc_control")
        if not control:
            raise ValueError(f"{cell.state_dir / 'run.json'} names no mock PLC control socket")
        self.mock = MockControl(str(control))
        # The drill's job ids (drill-local -> the cell's): the observers follow only these.
        self.drill_jobs: dict[str, str] = {}
        self.console = ConsoleObserver(
            self.sessions, self.recorder, lambda cell_id: cell_id in self.drill_jobs.values()
        )
        self._mock_observer = MockObserver(self.mock, self.recorder)
        self._pki_dir = pki_dir
        self._own_pki: tempfile.TemporaryDirectory[str] | None = None
        self.mes: MesClient | None = None
        self._tasks: list[asyncio.Task[None]] = []

    async def __aenter__(self) -> CellLink:
        try:
            await self._mock_observer.start()
            self._tasks.append(asyncio.create_task(self._mock_observer.run()))
            self._tasks.append(asyncio.create_task(self.console.run()))
            async with asyncio.timeout(CONNECT_TIMEOUT_S):
                await self.console.connected.wait()
        except BaseException:
            await self.aclose()
            raise
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.aclose()

    def mes_client(self, job_id: Callable[[str], str]) -> MesClient:
        """The MES client (made on first use, connected by the caller)."""
        if self.mes is None:
            pki = self._pki_dir
            if pki is None:
                self._own_pki = tempfile.TemporaryDirectory(prefix="drill-mes-pki-")
                pki = Path(self._own_pki.name)
            opcua = str(self.cell.endpoints.get("opcua") or "")
            self.mes = MesClient(opcua, pki, self.recorder, job_id)
        self.mes.job_id = job_id
        return self.mes

    async def aclose(self) -> None:
        """Stop the observers, close every connection; safe to call twice."""
        tasks, self._tasks = self._tasks, []
        for task in tasks:
            task.cancel()
        if tasks:
            await asyncio.wait(tasks, timeout=5)
        if self.mes is not None:
            await self.mes.disconnect()
        await self.sessions.aclose()
        await self.mock.aclose()
        if self._own_pki is not None:
            self._own_pki.cleanup()
            self._own_pki = None
