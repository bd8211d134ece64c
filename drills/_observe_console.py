"""The console as the runner sees it: one logged-in HTTP client per sim user, and the event
stream (`/api/events`) followed as the sim viewer."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections.abc import Callable
from typing import Any

import httpx

from drills._observe import Recorder
from drills._results import Lane

log = logging.getLogger(__name__)

# The account that watches: it may read everything (the ledger too) and change nothing.
VIEWER = "viewer"


class ConsoleError(Exception):
    """The console refused or did not answer a call the runner needed."""


class Sessions:
    """One logged-in client per sim user (password `<user>-sim`), with its CSRF token."""

    def __init__(self, base_url: str, timeout_s: float = 5.0) -> None:
        self.base_url = base_url.rstrip("/")
        self._timeout_s = timeout_s
        self._clients: dict[str, httpx.AsyncClient] = {}
        self._lock = asyncio.Lock()

    async def client(self, user: str) -> httpx.AsyncClient:
        """The user's client, logged in on first use."""
        async with self._lock:
            client = self._clients.get(user)
            if client is None:
                client = httpx.AsyncClient(base_url=self.base_url, timeout=self._timeout_s)
                try:
                    await self._login(client, user)
                except BaseException:
                    await client.aclose()
                    raise
                self._clients[user] = client
            return client

    async def _login(self, client: httpx.AsyncClient, user: str) -> None:
        try:
            answer = await client.post(
                "/api/session", json={"username": user, "password": f"{user}-sim"}
            )
        except httpx.HTTPError as err:
            raise ConsoleError(f"log in as {user}: {err!r}") from err
        if answer.status_code != 200:
            raise ConsoleError(f"log in as {user}: HTTP {answer.status_code} {answer.text[:200]}")
        client.headers["X-CSRF-Token"] = answer.json()["csrf_token"]

    async def call(
        self, user: str, method: str, path: str, body: Any = None, params: Any = None
    ) -> httpx.Response:
        """One call as `user`; logs in again once if the session ended (a restarted console)."""
        for attempt in (1, 2):
            client = await self.client(user)
            try:
                response = await client.request(method, path, json=body, params=params)
            except httpx.HTTPError as err:
                if attempt == 2:
                    raise ConsoleError(f"{method} {path} as {user}: {err!r}") from err
                await asyncio.sleep(0.2)
                continue
            if response.status_code == 401 and attempt == 1:
                await self.forget(user)
                continue
            return response
        raise AssertionError("unreachable")

    async def get_json(self, path: str, user: str = VIEWER, params: Any = None) -> Any:
        """GET a route's JSON; ConsoleError unless 200."""
        response = await self.call(user, "GET", path, params=params)
        if response.status_code != 200:
            raise ConsoleError(f"GET {path}: HTTP {response.status_code} {response.text[:200]}")
        return response.json()

    async def forget(self, user: str) -> None:
        """Drop a user's client (its session is gone)."""
        async with self._lock:
            client = self._clients.pop(user, None)
        if client is not None:
            await client.aclose()

    async def aclose(self) -> None:
        """Log out every user and close the clients."""
        async with self._lock:
            clients, self._clients = self._clients, {}
        for client in clients.values():
            with contextlib.suppress(httpx.HTTPError):
                await client.delete("/api/session")
            await client.aclose()


def banner_of(status: dict[str, Any] | None) -> str:
    """The safety banner's words, as the console page renders them from the status."""
    if not status:
        return "SAFETY UNKNOWN No live data: the console has lost its connection"
    safety = status.get("safety") or {}
    if safety.get("unknown"):
        state = "SAFETY UNKNOWN"
    else:
        state = "SAFE" if safety.get("ok") else "NOT SAFE"
    texts = list(safety.get("reason_texts") or safety.get("reasons") or [])
    if safety.get("detail"):
        texts.append(str(safety["detail"]))
    words = "No safety reason stops the cell" if safety.get("ok") else "; ".join(texts)
    return f"{state} {words}"


class ConsoleObserver:
    """Follows `/api/events` as the viewer: status, approvals, alarms.

    Approvals are kept by id: one that leaves the pending list is read once more by id for its
    final state. Jobs are not taken from the stream (it carries them up to a second late): the
    runner reads the drill's jobs by id (`_observe_polls.job_poller`).
    """

    def __init__(
        self, sessions: Sessions, recorder: Recorder, is_drill_job: Callable[[str], bool]
    ) -> None:
        self._sessions = sessions
        self._recorder = recorder
        self._is_drill_job = is_drill_job
        self._approvals: dict[str, dict[str, Any]] = {}
        self._alarms: dict[str, dict[str, Any]] = {}
        self._connected = asyncio.Event()
        self._lost = False
        # When an alarm last went active (monotonic ns): the alarm service marks activations
        # within its first-out window of a cascade's first as followers.
        self.last_activation_ns: int | None = None

    @property
    def connected(self) -> asyncio.Event:
        """Set once the first status arrived."""
        return self._connected

    def begin_drill(self) -> None:
        """Forget the jobs and approvals of earlier drills (their ids are not this drill's)."""
        self._approvals = {}
        self._recorder.set("jobs", {})
        self._recorder.set("approvals", {})

    async def run(self) -> None:
        """Until cancelled: follow the stream, reconnecting when it ends."""
        while True:
            try:
                await self._follow()
                raise ConsoleError("the event stream ended")  # a restarted console, say
            except (httpx.HTTPError, ConsoleError, ValueError) as err:
                if not self._connected.is_set():
                    log.debug("console event stream not up yet: %r", err)
                elif not self._lost:
                    log.warning("console event stream lost: %r", err)
                    self._recorder.note(Lane.SAFETY, "console stream lost", {"error": repr(err)})
                    self._recorder.set("status", None)
                    self._lost = True
            await asyncio.sleep(0.2)

    async def _follow(self) -> None:
        client = await self._sessions.client(VIEWER)
        async with client.stream("GET", "/api/events", timeout=httpx.Timeout(5, read=30)) as s:
            if s.status_code == 401:
                await self._sessions.forget(VIEWER)
                raise ConsoleError("event stream: session ended")
            if s.status_code != 200:
                raise ConsoleError(f"event stream: HTTP {s.status_code}")
            event, data = "", []
            async for line in s.aiter_lines():
                if line.startswith("event:"):
                    event = line[6:].strip()
                elif line.startswith("data:"):
                    data.append(line[5:].strip())
                elif not line:
                    if event and data:
                        await self._on_event(event, json.loads("\n".join(data)))
                    event, data = "", []

    async def _on_event(self, topic: str, payload: Any) -> None:
        at_ns = self._recorder.clock.monotonic_ns()
        if topic == "status":
            if self._lost:
                log.info("console event stream back")
                self._recorder.note(Lane.SAFETY, "console stream back", {})
                self._lost = False
            self._on_status(payload, at_ns)
            self._connected.set()
        elif topic == "approvals":
            await self._on_approvals(payload, at_ns)
        elif topic == "alarms":
            self._on_alarms(payload, at_ns)
        elif topic == "session-ended":
            await self._sessions.forget(VIEWER)

    def _on_status(self, status: dict[str, Any], at_ns: int) -> None:
        before = self._recorder.last("status") or {}
        self._recorder.set("status", status, at_ns)
        safety, old = status.get("safety", {}), before.get("safety", {})
        if (safety.get("ok"), safety.get("reasons")) != (old.get("ok"), old.get("reasons")):
            label = "OK" if safety.get("ok") else "NOT OK"
            if not safety.get("ok") and safety.get("reasons"):
                label += ": " + ", ".join(safety["reasons"])
            self._recorder.note(
                Lane.SAFETY,
                label,
                {"source": "console", "revision": safety.get("revision")},
                at_ns,
            )

    async def _on_approvals(self, pending: list[dict[str, Any]], at_ns: int) -> None:
        now = {str(a["id"]): a for a in pending if self._is_ours(a)}
        left = [a_id for a_id in self._approvals if a_id not in now]
        for a_id, approval in now.items():
            self._set_approval(a_id, approval, at_ns)
        for a_id in left:
            if self._approvals[a_id].get("state") != "pending":
                continue
            try:
                final = await self._sessions.get_json(f"/api/approvals/{a_id}")
            except ConsoleError as err:
                log.warning("approval %s: %s", a_id, err)
                continue
            self._set_approval(a_id, final, self._recorder.clock.monotonic_ns())

    def _is_ours(self, approval: dict[str, Any]) -> bool:
        job_id = approval.get("job_id")
        return (bool(job_id) and self._is_drill_job(str(job_id))) or not job_id

    def _set_approval(self, a_id: str, approval: dict[str, Any], at_ns: int) -> None:
        old = self._approvals.get(a_id)
        if old == approval:
            return
        self._approvals[a_id] = approval
        self._recorder.set("approvals", dict(self._approvals), at_ns)
        if old is None or old.get("state") != approval.get("state"):
            what = approval.get("action", "")
            label = f"{what} {approval.get('state')}"
            if approval.get("reason") and approval.get("state") != "pending":
                label += f": {approval['reason']}"
            self._recorder.note(
                Lane.APPROVAL, label, {"id": a_id, "job_id": approval.get("job_id")}, at_ns
            )

    def _on_alarms(self, alarms: list[dict[str, Any]], at_ns: int) -> None:
        now = {str(a["key"]): a for a in alarms}
        self._recorder.set("alarms", alarms, at_ns)
        for key, alarm in now.items():
            old = self._alarms.get(key)
            if alarm.get("state") == "unack_active" and (old or {}).get("state") != "unack_active":
                self.last_activation_ns = at_ns
            if old is None or old.get("state") != alarm.get("state"):
                self._recorder.note(
                    Lane.ALARM,
                    f"{key} {alarm.get('state')}",
                    {
                        "key": key,
                        "latched": alarm.get("latched"),
                        "first_out": alarm.get("first_out"),
                    },
                    at_ns,
                )
        for key in self._alarms:
            if key not in now:
                self._recorder.note(Lane.ALARM, f"{key} normal", {"key": key}, at_ns)
        self._alarms = now

    async def approval_refresh(self, a_id: str) -> None:
        """Read one approval by id again (its state after it left the pending list)."""
        final = await self._sessions.get_json(f"/api/approvals/{a_id}")
        self._set_approval(a_id, final, self._recorder.clock.monotonic_ns())

    def pending_approvals(self) -> list[dict[str, Any]]:
        """This drill's approvals that are pending, oldest first."""
        pending = [a for a in self._approvals.values() if a.get("state") == "pending"]
        return sorted(pending, key=lambda a: str(a.get("requested_at")))
