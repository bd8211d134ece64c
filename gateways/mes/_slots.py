"""Slots per client: what one client may hold of the MES server's connections, sessions and
subscriptions, so that nobody else's use of them keeps the plant MES out.

Four pools, each capped on its own:

- **Connections before Hello**: at most `silent_max` (128); one that has not sent Hello within
  `hello_timeout_s` (2 s) is closed, and when the pool is full a new connection takes the place
  of the oldest silent one (a client that means to talk sends Hello at once).
- **Connections opening a session** (Hello said, no activated session yet): `opening_max`
  server-wide and `opening_per_address` per peer address; a Hello past them is refused (the
  connection closed). asyncua closes one that has not activated a session within its
  `max_pending_activation_seconds` (10 s). Neither pool counts against the room for sessions.
- **Sessions** (counted at ActivateSession, when the user is known): `sessions_max` server-wide,
  of which `sessions_reserved_for_mes` only users with the `mes` role may take, and at most
  `sessions_per_client` per client certificate (SHA-256 thumbprint of the channel's
  certificate) and as many per user. A session holds one connection, so this caps the
  authenticated connections too. Refused: BadTooManySessions.
- **Subscriptions** (at CreateSubscription): the same shape with `subscriptions_max`,
  `subscriptions_reserved_for_mes` and `subscriptions_per_client`; anonymous sessions (the
  NoSecurity endpoint of `--sim`) hold at most `anonymous_subscriptions_max` together.
  Subscriptions of a session whose client has gone keep counting against that client until the
  session timeout ends them, never against anyone else. Refused: BadTooManySubscriptions.

Every refusal is counted (`statistics()`, and Server/ServerDiagnostics RejectedSessionCount and
RejectedRequestsCount through gateways/mes/_diagnostics.py) and logged once per client and
reason per minute, with how many were refused since the last line.

The hooks into asyncua 2.1.0 (re-check them on every upgrade): `admit` runs for each new
connection from `iserver.asyncio_transports` (asyncua appends the transport in
`OPCUAProtocol.connection_made`, after its own `max_connections` check, which is set to the sum
of the pools so it never refuses first); it wraps `UaProcessor.process` to see the Hello.
`_SlotUserManager` wraps the user manager: `InternalSession.activate_session` calls its
`get_user` synchronously, inside the session's own `activate_session` (which names itself in
`_ACTIVATING`), so a refusal raised there leaves the session as it was. `_MesSession.
create_subscription` (gateways/mes/_sessions.py) asks `check_subscription` first.
"""

from __future__ import annotations

import asyncio
import contextvars
import functools
import logging
import weakref
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from asyncua import ua
from asyncua.common.utils import ServiceError
from asyncua.crypto.permission_rules import User
from asyncua.server.internal_session import SessionState
from asyncua.server.user_managers import UserManager

from cell import Clock, Role
from cell._certs import thumbprint_of
from gateways.mes._users import MesUser

log = logging.getLogger(__name__)

# A refusal for the same client and reason is logged at most this often (with counts).
REFUSAL_LOG_INTERVAL_S = 60.0


@dataclass(frozen=True, slots=True)
class SlotCaps:
    """The caps; the defaults are the MES server's (docs/mes.md, "Limits")."""

    hello_timeout_s: float = 2.0
    silent_max: int = 128
    opening_max: int = 64
    opening_per_address: int = 16
    sessions_max: int = 32
    sessions_reserved_for_mes: int = 8
    sessions_per_client: int = 16
    subscriptions_max: int = 64
    subscriptions_reserved_for_mes: int = 16
    subscriptions_per_client: int = 16
    anonymous_subscriptions_max: int = 2

    @property
    def connections_max(self) -> int:
        """Every TCP connection together: silent, opening, and one per session."""
        return self.silent_max + self.opening_max + self.sessions_max

    def describe(self) -> str:
        """The caps in one line, for the start-up log."""
        return (
            f"connections before Hello {self.silent_max} (Hello within "
            f"{self.hello_timeout_s:g} s), opening a session {self.opening_max} "
            f"({self.opening_per_address} per address); sessions {self.sessions_max} "
            f"({self.sessions_reserved_for_mes} reserved for role mes, "
            f"{self.sessions_per_client} per client certificate and per user); subscriptions "
            f"{self.subscriptions_max} ({self.subscriptions_reserved_for_mes} reserved for role "
            f"mes, {self.subscriptions_per_client} per client certificate and per user, "
            f"{self.anonymous_subscriptions_max} for anonymous sessions together)"
        )


@dataclass(frozen=True, slots=True)
class Holder:
    """Who holds a session (or asks for one): the user and the channel's client certificate."""

    user: str
    mes: bool  # the user has the mes role: may use the reserved room
    anonymous: bool
    certificate: bytes = field(default=b"", repr=False)  # DER; b"" on NoSecurity


def holder_of(user: MesUser | None, certificate: bytes) -> Holder:
    """The holder for a user (None: nobody this gateway vouched for) on a certificate."""
    if user is None:
        return Holder("", mes=False, anonymous=True, certificate=certificate)
    return Holder(
        user.name,
        mes=Role.MES in user.roles,
        anonymous=user.via == "anonymous",
        certificate=certificate,
    )


def refusal(
    holder: Holder,
    held: Iterable[Holder],
    *,
    total_max: int,
    reserved_for_mes: int,
    per_client: int,
    anonymous_max: int | None = None,
) -> str | None:
    """Why `holder` may not have one more of what `held` (one entry per item held) already
    holds, or None when it may; pure, for sessions and subscriptions alike."""
    items = list(held)
    if len(items) >= total_max:
        return f"the server's {total_max} are all taken"
    if not holder.mes and sum(1 for h in items if not h.mes) >= total_max - reserved_for_mes:
        return f"the {total_max - reserved_for_mes} not reserved for role mes are taken"
    if (
        anonymous_max is not None
        and holder.anonymous
        and sum(1 for h in items if h.anonymous) >= anonymous_max
    ):
        return f"anonymous sessions hold their {anonymous_max} already"
    if holder.user and sum(1 for h in items if h.user == holder.user) >= per_client:
        return f"user {holder.user!r} holds {per_client} already"
    if holder.certificate and (
        sum(1 for h in items if h.certificate == holder.certificate) >= per_client
    ):
        return f"its client certificate holds {per_client} already"
    return None


@dataclass
class _Refused:
    """One client's refusals of one kind: logged once per interval, with counts."""

    logged_ns: int
    since_logged: int = 0
    total: int = 0


class _RefusalLog:
    """Counts refusals; logs the first of each (kind, client) and then at most once a minute."""

    def __init__(self, clock: Clock) -> None:
        self._clock = clock
        self._seen: dict[tuple[str, str], _Refused] = {}
        self.counts: Counter[str] = Counter()

    def note(self, kind: str, client: str, why: str) -> None:
        """Count one refusal of `kind` for `client`; log it unless logged within the minute."""
        self.counts[kind] += 1
        now = self._clock.monotonic_ns()
        key = (kind, client)
        entry = self._seen.get(key)
        interval_ns = int(REFUSAL_LOG_INTERVAL_S * 1e9)
        if entry is None or now - entry.logged_ns >= interval_ns:
            if entry is None:
                entry = self._seen[key] = _Refused(now)
                if len(self._seen) > 1024:  # bounded: forget those not refused for a minute
                    self._forget(now - interval_ns)
            entry.total += 1
            log.warning(
                "OPC UA %s refused for %s: %s (%d refused in the last minute, %d in all)",
                kind,
                client,
                why,
                entry.since_logged + 1,
                entry.total,
                extra={"refused": kind, "client": client, "count": entry.since_logged + 1},
            )
            entry.logged_ns, entry.since_logged = now, 0
            return
        entry.since_logged += 1
        entry.total += 1

    def _forget(self, before_ns: int) -> None:
        for key in [k for k, e in self._seen.items() if e.logged_ns < before_ns]:
            del self._seen[key]


@dataclass(eq=False)
class _Opening:
    """A connection that has not activated a session yet, as this gateway sees it (by its
    protocol object, weakly: this holds nothing of the connection, so nothing keeps it alive)."""

    address: str
    opened_ns: int
    hello: bool = False


_ACTIVATING: contextvars.ContextVar[Any] = contextvars.ContextVar(
    "mes_opcua_activating", default=None
)
# Set when the session cap refused the activation being served (read by the activation's
# outcome: the credentials were right, so it is not a refused login).
_CAP_REFUSED: contextvars.ContextVar[bool] = contextvars.ContextVar(
    "mes_session_cap_refused", default=False
)


class Slots:
    """The caps of the module docstring, applied to one asyncua server."""

    def __init__(self, iserver: Any, caps: SlotCaps, clock: Clock) -> None:
        self._iserver = iserver
        self.caps = caps
        self._clock = clock
        self._refusals = _RefusalLog(clock)
        self._openings: weakref.WeakKeyDictionary[Any, _Opening] = weakref.WeakKeyDictionary()
        self._timers: set[asyncio.Task[None]] = set()

    def statistics(self) -> dict[str, int]:
        """Refusals so far by kind (connection, session, subscription)."""
        return dict(self._refusals.counts)

    # -- connections ------------------------------------------------------------------------

    def admit(self, transport: Any) -> None:
        """A new connection: make room for it among the silent ones; watch that it says Hello
        in time."""
        protocol = transport.get_protocol()
        processor = getattr(protocol, "processor", None)
        clients = getattr(protocol, "clients", None)
        if processor is None or clients is None or not hasattr(processor, "process"):
            log.error("cannot cap a new OPC UA connection (asyncua changed?); closing it")
            transport.close()
            return
        opening = _Opening(_address_of(transport), self._clock.monotonic_ns())
        self._openings[protocol] = opening
        processor.process = functools.partial(self._process, opening, clients, processor.process)
        silent = [(t, o) for t, o in self._pending(clients) if not o.hello and o is not opening]
        if len(silent) >= self.caps.silent_max:
            oldest, at = min(silent, key=lambda pair: pair[1].opened_ns)
            self._refusals.note(
                "connection",
                at.address,
                f"{self.caps.silent_max} connections are silent: closed the oldest for a new one",
            )
            oldest.close()
        timer = asyncio.ensure_future(self._hello_deadline(transport, opening))
        self._timers.add(timer)
        timer.add_done_callback(self._timers.discard)

    def _pending(self, clients: Iterable[Any]) -> list[tuple[Any, _Opening]]:
        """The connections still opening (transport, what we know): open, and without an
        activated session."""
        found = []
        for protocol in list(clients):
            opening = self._openings.get(protocol)
            transport = getattr(protocol, "transport", None)
            if opening is None or transport is None or transport.is_closing():
                continue
            session = getattr(protocol.processor, "session", None)
            if session is not None and session.is_activated():
                continue
            found.append((transport, opening))
        return found

    async def _process(
        self, opening: _Opening, clients: Any, original: Any, header: Any, body: Any
    ) -> Any:
        if header.MessageType == ua.MessageType.Hello and not opening.hello:
            why = self._opening_refusal(opening, clients)
            if why is not None:
                self._refusals.note("connection", opening.address, why)
                return False  # asyncua closes the connection
            opening.hello = True
        return await original(header, body)

    def _opening_refusal(self, opening: _Opening, clients: Any) -> str | None:
        talking = [o for _, o in self._pending(clients) if o.hello and o is not opening]
        if len(talking) >= self.caps.opening_max:
            return f"{self.caps.opening_max} connections are opening sessions already"
        same = sum(1 for o in talking if o.address == opening.address)
        if same >= self.caps.opening_per_address:
            return f"{same} connections from {opening.address} are opening sessions already"
        return None

    async def _hello_deadline(self, transport: Any, opening: _Opening) -> None:
        # From when it connected, not from when this task first ran.
        deadline_ns = opening.opened_ns + int(self.caps.hello_timeout_s * 1e9)
        remaining_s = (deadline_ns - self._clock.monotonic_ns()) / 1e9
        if remaining_s > 0:
            await self._clock.sleep(remaining_s)
        if not opening.hello and not transport.is_closing():
            self._refusals.note(
                "connection", opening.address, f"no Hello within {self.caps.hello_timeout_s:g} s"
            )
            transport.close()

    # -- sessions ---------------------------------------------------------------------------

    def check_session(self, session: Any, user: MesUser | None) -> None:
        """Raise BadTooManySessions when `user` may not activate `session` now."""
        holder = holder_of(user, bytes(getattr(session, "channel_certificate", b"")))
        held = [
            _holder_of_session(s)
            for s in self._sessions()
            if s is not session and s.state == SessionState.Activated
        ]
        why = refusal(
            holder,
            held,
            total_max=self.caps.sessions_max,
            reserved_for_mes=self.caps.sessions_reserved_for_mes,
            per_client=self.caps.sessions_per_client,
        )
        if why is not None:
            self._refusals.note("session", _client_name(holder, session), why)
            _CAP_REFUSED.set(True)
            raise ServiceError(ua.StatusCodes.BadTooManySessions)

    def check_subscription(self, session: Any) -> None:
        """Raise BadTooManySubscriptions when `session` may not create one more subscription."""
        holder = _holder_of_session(session)
        by_id = {s.session_id: s for s in self._sessions()}
        nobody = Holder("", mes=False, anonymous=False)  # a session gone: room, nobody's own
        held = [
            _holder_of_session(owner) if owner is not None else nobody
            for subscription in self._iserver.subscription_service.subscriptions.values()
            for owner in (by_id.get(subscription.session_id),)
        ]
        why = refusal(
            holder,
            held,
            total_max=self.caps.subscriptions_max,
            reserved_for_mes=self.caps.subscriptions_reserved_for_mes,
            per_client=self.caps.subscriptions_per_client,
            anonymous_max=self.caps.anonymous_subscriptions_max,
        )
        if why is not None:
            self._refusals.note("subscription", _client_name(holder, session), why)
            raise ServiceError(ua.StatusCodes.BadTooManySubscriptions)

    def _sessions(self) -> list[Any]:
        return list(getattr(self._iserver, "_external_sessions", {}).values())


class _SlotUserManager(UserManager):  # type: ignore[misc]
    """The user manager, with the session caps applied to the user it vouches for."""

    def __init__(self, inner: UserManager, slots: Slots) -> None:
        self.inner = inner
        self.slots = slots

    def get_user(
        self,
        iserver: Any,
        username: str | None = None,
        password: str | None = None,
        certificate: Any = None,
    ) -> User | None:
        user = self.inner.get_user(
            iserver, username=username, password=password, certificate=certificate
        )
        session = _ACTIVATING.get()
        if user is not None and session is not None:
            self.slots.check_session(session, _mes_of(user))
        return user


def activating(session: Any) -> contextvars.Token[Any]:
    """Name `session` as the one being activated (for the session cap); reset the token after."""
    _CAP_REFUSED.set(False)
    return _ACTIVATING.set(session)


def done_activating(token: contextvars.Token[Any]) -> None:
    """The activation named by `token` is over."""
    _ACTIVATING.reset(token)


def refused_by_session_cap() -> bool:
    """Whether the session cap refused the activation this task served last."""
    return _CAP_REFUSED.get()


def slots_of(server: Any) -> Slots | None:
    """The slots applied to an asyncua server by `configure_security`, or None."""
    manager = getattr(getattr(server, "iserver", None), "user_manager", None)
    return manager.slots if isinstance(manager, _SlotUserManager) else None


def _mes_of(user: Any) -> MesUser | None:
    mes = getattr(user, "mes", None)
    return mes if isinstance(mes, MesUser) else None


def _holder_of_session(session: Any) -> Holder:
    return holder_of(
        _mes_of(getattr(session, "user", None)),
        bytes(getattr(session, "channel_certificate", b"") or b""),
    )


def _client_name(holder: Holder, session: Any) -> str:
    """How a refusal log line names the client: certificate thumbprint, user and address."""
    parts = []
    if holder.certificate:
        parts.append(f"certificate {thumbprint_of(holder.certificate)[:16]}")
    if holder.user:
        parts.append(f"user {holder.user!r}")
    name = getattr(session, "name", None)
    if isinstance(name, tuple) and name:
        parts.append(f"from {name[0]}")
    return ", ".join(parts) or "an unknown client"


def _address_of(transport: Any) -> str:
    peer = transport.get_extra_info("peername")
    if isinstance(peer, tuple) and peer:
        return str(peer[0])
    return str(peer or "unknown")
