"""Security of the MES OPC UA server: certificates, trust store, users, roles and who is calling.

The contract the server module codes against:

`await configure_security(server, settings, identity, *, record=None, clock=None)`
    Call it after `await server.init()` and before `server.start()` (and before binding the
    model's methods is fine too). It

    - loads the server's certificate and key from `<state_dir>/opcua/pki/own/` (made by
      `cell certs init`; in `--sim` made on first start when missing; outside `--sim` a missing
      or expired certificate is a `SecurityConfigError`, so the service refuses to start) and
      sets the server's application URI to the one in the certificate;
    - offers Basic256Sha256 and Aes256_Sha256_RsaPss, SignAndEncrypt only; NoSecurity only in
      `--sim`, and that endpoint offers the anonymous token only;
    - users: user name and password, checked by the identity service (never in this process),
      only on an encrypted channel; X.509 user certificates listed in `[mes.certificate_users]`
      of the config (by SHA-256 thumbprint, to a name and role `mes` or `viewer`); anonymous only
      in `--sim`, and then read-only (role viewer);
    - client application certificates are checked against the trust store: outside `--sim` an
      unknown certificate is refused (BadCertificateUntrusted) and filed under `rejected/` until
      `cell certs trust` moves it to `trusted/`; in `--sim` it is trusted on first use. A
      certificate an administrator rejected stays rejected, in `--sim` too;
    - session timeout at most `[opcua] session_timeout_s`, 60 s by default
      (`iserver.max_session_timeout_ms`), and lowered message, chunk, connection, subscription
      and monitored-item limits (notes/opcua-asyncua.md §6);
    - a permission ruleset: Read, Browse, subscriptions and monitored items for every logged-in
      user; Call only as `may_call` allows; Write, HistoryUpdate, AddNodes, DeleteNodes,
      AddReferences, DeleteReferences and TransferSubscriptions refused for everyone. A refusal
      is a ServiceFault BadUserAccessDenied for the whole request (asyncua's way).

    `identity` is anything with `login(username, password, terminal) -> LoginResult`,
    `logout(token)` and `account_roles(username)`: `cell.IdentityClient` in the service.
    `record` (the service's ledger recorder) receives `opcua.session_activated`,
    `opcua.login_refused`, `opcua.cert_rejected_unknown` and `opcua.cert_trusted_on_first_use`
    entries, and the command line's trust changes found in the outbox at start. Keep following
    that outbox with
    `follow_trust_store(settings, record, clock)` as a task of the service.

`follow_accounts(server, identity, clock, record=None)`
    A task of the service: every `ACCOUNT_CHECK_S` (5 s) each open password session is checked
    against its account (`identity.account_roles`); a session whose account was disabled or
    whose OPC UA roles changed is closed (`opcua.session_ended` in the ledger), so the client's
    next request fails and its reconnect logs in afresh. X.509 and anonymous sessions are
    configured, not accounts, and are not re-checked.

`MesUser(name, roles, via)` and `current_user() -> MesUser | None`
    The user of the session whose Call is being served, for use inside an **async** method
    callback; None outside a client's call (the server's own calls, a sync callback, which
    asyncua runs in a thread without the context). It is set per Call request by the session,
    so it never leaks from one request or one client into another.

`may_call(user, method) -> bool`
    `method` is the method's BrowseName. Roles `mes` and `admin` may call the eleven ISA-95
    job order methods, both JobOrderResults request methods and the vendor `Stop`; `viewer`
    and anonymous users may call none. Methods in namespace 0 (the standard ones) are never job
    methods; of them only ConditionRefresh, ConditionRefresh2 and GetMonitoredItems (part of
    subscribing) are open to every logged-in user, and Acknowledge (the condition type's i=9111
    and every condition's own, BrowseName `0:Acknowledge`) to users for whom
    `may_acknowledge(user)` holds.

`may_acknowledge(user) -> bool`
    Whether the user's roles may acknowledge alarms: operators and above (ISA-18.2, as the
    alarm service ranks them; it checks again itself). Over OPC UA that is `admin` alone.

`MesUser.identity_token`
    The identity service's session token of a password user who may acknowledge alarms, kept
    for the OPC UA session's life so the alarm service can verify the person and roles itself;
    "" for every other user (their identity session is closed at once, as before). It is logged
    out when the OPC UA session closes (by the client or by the session timeout), when the
    session is activated for another user, and at once when the activation fails.

Why the login is checked before asyncua asks for it: asyncua 2.1.0's `UserManager.get_user` is
synchronous (`InternalSession.activate_session` calls it, and `UaProcessor` calls that without
awaiting), but the identity service is another process reached through a capability. So each
connection's `UaProcessor.process_message` is wrapped when the connection is made: an
ActivateSession request is read ahead (from a copy of the buffer), the password is checked with
`Identity.login(..., terminal="opcua:<client address>")` bounded by a timeout, and the verdict is
handed to `get_user` through a context variable of that request. A CreateSession request on a
secured channel has the channel's certificate checked against the trust store there too (asyncua
checks only the certificate a client chooses to repeat in CreateSession). When the wrap cannot be
installed the connection is closed: without it nobody could log in anyway.

The places where this module hooks into asyncua 2.1.0, each covered by the tests (re-check them
on every asyncua upgrade): `iserver.asyncio_transports` (to wrap each new connection's
processor), `iserver.create_session` (sessions of our class: Call with `current_user()`, Write
refused, the channel certificate remembered so a session moves to another channel only with the
same certificate), `iserver.add_endpoint` (the NoSecurity endpoint offers no password token),
`iserver.user_manager` and `iserver.certificate_validator`. asyncua opens a NoSecurity channel
for anyone (discovery needs one); outside `--sim` a session on it is refused (BadSecurityMode
Rejected) by the server, not only by a well-behaved client.

Roles over OPC UA: only `mes`, `viewer` and `admin` accounts may log in; operators and
supervisors are console people and are refused here, as the console refuses MES-only accounts.
The identity session opened to check the password is closed at once (the OPC UA session is this
gateway's, and the identity service keeps the login in the ledger), except for users who may
acknowledge alarms: theirs is kept as `MesUser.identity_token` (above). An OPC UA session idle
longer than the identity service's inactivity limit (15 min) outlives that token; an alarm
action is then refused until the client logs in again. Sessions still open when the server
stops are not logged out; the identity service expires them.
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import datetime
import functools
import hashlib
import hmac
import json
import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, Protocol, TypeVar

from asyncua import Server, ua
from asyncua.common.connection import TransportLimits
from asyncua.common.utils import ServiceError
from asyncua.crypto.permission_rules import PermissionRuleset, User, UserRole
from asyncua.server.internal_session import InternalSession, SessionState
from asyncua.server.user_managers import UserManager
from asyncua.ua.ua_binary import nodeid_from_binary, struct_from_binary
from cryptography import x509
from cryptography.hazmat.primitives.serialization import Encoding

from cell import Clock, LoginResult, Role, ServiceStartError, Settings, SystemClock
from cell._certs import CertificateError, CertificateStore, application_uri_of, thumbprint_of
from cell._types import AuditEntryDraft

log = logging.getLogger(__name__)

T = TypeVar("T")
Recorder = Callable[[AuditEntryDraft], Awaitable[int]]
Via = Literal["password", "certificate", "anonymous"]

LOGIN_TIMEOUT_S = 3.0  # below the asyncua client's 4 s request timeout
# How often open password sessions are checked against their account (disabled, roles).
ACCOUNT_CHECK_S = 5.0
LEDGER_TIMEOUT_S = 2.0
TRUST_STORE_PERIOD_S = 5.0
OPCUA_ROLES = frozenset({Role.MES, Role.VIEWER, Role.ADMIN})
JOB_ROLES = frozenset({Role.MES, Role.ADMIN})
# Operators and above acknowledge alarms (ISA-18.2); the alarm service checks again itself.
ALARM_ACK_ROLES = frozenset({Role.OPERATOR, Role.SUPERVISOR, Role.ADMIN})
JOB_METHODS = frozenset(
    {
        "Store",
        "StoreAndStart",
        "Start",
        "Stop",  # ISA-95 Stop and the vendor object's Stop
        "RequestFaultReset",  # the vendor object's: only asks, a person approves it
        "Abort",
        "Pause",
        "Resume",
        "Cancel",
        "Clear",
        "Update",
        "RevokeStart",
        "RequestJobResponseByJobOrderID",
        "RequestJobResponseByJobOrderState",
    }
)
# Standard methods that are part of subscribing, open to every logged-in user.
_SUBSCRIPTION_METHODS = frozenset(
    {
        ua.NodeId(ua.ObjectIds.ConditionType_ConditionRefresh),
        ua.NodeId(ua.ObjectIds.ConditionType_ConditionRefresh2),
        ua.NodeId(ua.ObjectIds.Server_GetMonitoredItems),
    }
)
_READ_REQUESTS = frozenset(
    ua.NodeId(getattr(ua.ObjectIds, f"{name}Request_Encoding_DefaultBinary"))
    for name in (
        "Read",
        "Browse",
        "BrowseNext",
        "TranslateBrowsePathsToNodeIds",
        "RegisterNodes",
        "UnregisterNodes",
        "HistoryRead",
        "CreateSubscription",
        "ModifySubscription",
        "DeleteSubscriptions",
        "SetPublishingMode",
        "Publish",
        "Republish",
        "CreateMonitoredItems",
        "ModifyMonitoredItems",
        "SetMonitoringMode",
        "SetTriggering",
        "DeleteMonitoredItems",
        "CloseSecureChannel",
    )
)
_ACKNOWLEDGE = ua.NodeId(ua.ObjectIds.AcknowledgeableConditionType_Acknowledge)
_ACKNOWLEDGE_NAME = ua.QualifiedName("Acknowledge", 0)
_CALL_REQUEST = ua.NodeId(ua.ObjectIds.CallRequest_Encoding_DefaultBinary)
_CREATE_SESSION = ua.NodeId(ua.ObjectIds.CreateSessionRequest_Encoding_DefaultBinary)
_ACTIVATE_SESSION = ua.NodeId(ua.ObjectIds.ActivateSessionRequest_Encoding_DefaultBinary)
_SECURE_POLICIES = [
    ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt,
    ua.SecurityPolicyType.Aes256Sha256RsaPss_SignAndEncrypt,
]


class SecurityConfigError(ServiceStartError):
    """The OPC UA server cannot be secured as configured; the message says what to do."""


class IdentityPort(Protocol):
    """The part of the Identity capability the MES server uses (`cell.IdentityClient`)."""

    async def login(self, username: str, password: str, terminal: str) -> LoginResult:
        """Verify the credentials and open a session."""
        ...

    async def logout(self, token: str) -> None:
        """End a session."""
        ...

    async def account_roles(self, username: str) -> frozenset[Role]:
        """The roles of an enabled account; empty for an unknown or disabled one."""
        ...


@dataclass(frozen=True, slots=True)
class MesUser:
    """Who an OPC UA session belongs to, as this gateway decided at activation."""

    name: str
    roles: frozenset[Role]
    via: Via
    terminal: str = ""  # "opcua:<client address>", for the records of what this user asks
    # The identity session kept for alarm actions (module docstring); never logged or compared.
    identity_token: str = field(default="", repr=False, compare=False)

    @property
    def may_change_jobs(self) -> bool:
        """Whether this user may call the job order methods."""
        return bool(self.roles & JOB_ROLES)


ANONYMOUS = MesUser("anonymous", frozenset({Role.VIEWER}), "anonymous")

_CALLER: contextvars.ContextVar[MesUser | None] = contextvars.ContextVar(
    "mes_opcua_caller", default=None
)


def current_user() -> MesUser | None:
    """The user whose Call is being served; None outside a client's call."""
    return _CALLER.get()


def may_call(user: MesUser | None, method: str) -> bool:
    """Whether `user` may call the method with this BrowseName; deny by default."""
    return user is not None and user.may_change_jobs and method in JOB_METHODS


def may_acknowledge(user: MesUser | None) -> bool:
    """Whether `user`'s roles may acknowledge alarms (operators and above)."""
    return user is not None and bool(user.roles & ALARM_ACK_ROLES)


@dataclass(frozen=True, slots=True)
class CertificateUser:
    """One line of `[mes.certificate_users]`: a user certificate's name and role."""

    name: str
    role: Role


def certificate_users(settings: Settings) -> dict[str, CertificateUser]:
    """The `[mes.certificate_users]` table, by thumbprint (the config checked its form)."""
    if not settings.mes_certificate_users_json:
        return {}
    table = json.loads(settings.mes_certificate_users_json)
    return {
        thumbprint: CertificateUser(str(entry["name"]), Role(entry["role"]))
        for thumbprint, entry in table.items()
    }


# ----------------------------------------------------------------------------- time bounds


async def _within(clock: Clock, seconds: float, work: Awaitable[T]) -> T:
    """Await `work`, or raise TimeoutError once `seconds` have passed on `clock`."""
    job = asyncio.ensure_future(work)
    timer = asyncio.ensure_future(clock.sleep(seconds))
    try:
        await asyncio.wait({job, timer}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        timer.cancel()
    if not job.done():
        job.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await job
        raise TimeoutError(f"no answer within {seconds} s")
    return job.result()


# ----------------------------------------------------------------------------- users


@dataclass
class _UaUser(User):  # type: ignore[misc]
    """asyncua's user record, carrying the MesUser this gateway decided on."""

    mes: MesUser | None = None


@dataclass(frozen=True, slots=True)
class _Verdict:
    """What the read-ahead of one ActivateSession decided, for `get_user` to apply."""

    kind: Literal["username", "certificate", "anonymous", "other"]
    user: MesUser | None
    reason: str = ""
    username: str = ""
    password_sha256: bytes = b""
    certificate: bytes = b""


_VERDICT: contextvars.ContextVar[_Verdict | None] = contextvars.ContextVar(
    "mes_opcua_activation", default=None
)


class _MesUserManager(UserManager):  # type: ignore[misc]
    """Applies the verdict the read-ahead made; refuses whatever it did not vouch for."""

    def get_user(
        self,
        iserver: Any,
        username: str | None = None,
        password: str | None = None,
        certificate: Any = None,
    ) -> User | None:
        verdict = _VERDICT.get()
        if verdict is None or verdict.user is None:
            return None
        if verdict.kind == "username":
            # The very token the identity service checked, not another one.
            digest = hashlib.sha256((password or "").encode()).digest()
            if username != verdict.username or not hmac.compare_digest(
                digest, verdict.password_sha256
            ):
                return None
        elif verdict.kind == "certificate":
            if certificate is None or bytes(certificate) != verdict.certificate:
                return None
        elif verdict.kind != "anonymous" or username is not None:
            return None
        role = UserRole.Anonymous if verdict.user.via == "anonymous" else UserRole.User
        return _UaUser(role=role, name=verdict.user.name, mes=verdict.user)


def _mes_user_of(session_user: Any) -> MesUser | None:
    mes = getattr(session_user, "mes", None)
    return mes if isinstance(mes, MesUser) else None


class _MesSession(InternalSession):  # type: ignore[misc]
    """A client session: Call runs with the caller in `current_user()`; Write is refused."""

    # The certificate of the channel the session was created on (b"" for NoSecurity).
    channel_certificate: bytes = b""
    # The rules of `configure_security`; a session without them may call nothing.
    rules: _MesRuleset | None = None
    # Logs out the user's kept identity session when this session closes.
    end_identity: _EndIdentity | None = None

    async def close_session(self, delete_subs: bool = True) -> None:
        await super().close_session(delete_subs)
        end, self.end_identity = self.end_identity, None  # once: a closed session stays closed
        if end is not None:
            await end(_mes_user_of(self.user))

    async def call(self, params: list[Any]) -> list[Any]:
        user = _mes_user_of(self.user)
        rules = self.rules
        if rules is None or not all(rules.may_call_node(user, m.MethodId) for m in params):
            return [
                ua.CallMethodResult(StatusCode=ua.StatusCode(ua.StatusCodes.BadUserAccessDenied))
                for _ in params
            ]
        token = _CALLER.set(user)
        try:
            results: list[Any] = await super().call(params)
            return results
        finally:
            _CALLER.reset(token)

    async def write(self, params: Any) -> list[Any]:
        return [ua.StatusCode(ua.StatusCodes.BadUserAccessDenied) for _ in params.NodesToWrite]


@dataclass(frozen=True, slots=True)
class _EndIdentity:
    """Logs a kept identity session out (bounded in time); a failure is logged."""

    identity: IdentityPort
    clock: Clock

    async def __call__(self, user: MesUser | None) -> None:
        if user is None or not user.identity_token:
            return
        try:
            await _within(self.clock, LOGIN_TIMEOUT_S, self.identity.logout(user.identity_token))
        except Exception as err:
            log.warning("could not close the identity session of %r: %s", user.name, err)


class _MesRuleset(PermissionRuleset):  # type: ignore[misc]
    """Per request type, and per method for Call; deny by default."""

    def __init__(self, aspace: Any) -> None:
        self._aspace = aspace

    def check_validity(self, user: Any, action_type_id: Any, body: Any) -> bool:
        mes = _mes_user_of(user)
        if mes is None:
            return False  # a session that was never activated by this gateway
        if action_type_id in _READ_REQUESTS:
            return True
        if action_type_id == _CALL_REQUEST:
            try:
                call = struct_from_binary(ua.CallParameters, body.copy())
            except Exception:
                return False
            return all(self.may_call_node(mes, m.MethodId) for m in call.MethodsToCall)
        return False

    def may_call_node(self, user: MesUser | None, method_id: Any) -> bool:
        """Whether `user` may call the method node `method_id`."""
        if user is None:
            return False
        if method_id in _SUBSCRIPTION_METHODS:
            return True
        value = self._aspace.read_attribute_value(method_id, ua.AttributeIds.BrowseName)
        name = getattr(getattr(value, "Value", None), "Value", None)
        if method_id == _ACKNOWLEDGE or name == _ACKNOWLEDGE_NAME:
            return may_acknowledge(user)
        if not isinstance(name, ua.QualifiedName) or name.NamespaceIndex == 0:
            return False
        return may_call(user, name.Name)


# ----------------------------------------------------------------------------- trust store


class _ClientCertificates:
    """Checks client application certificates against the trust store, with the ledger."""

    def __init__(self, store: CertificateStore, sim: bool, clock: Clock, ledger: _Ledger) -> None:
        self._store = store
        self._sim = sim
        self._clock = clock
        self._ledger = ledger

    def _now(self) -> datetime.datetime:
        return datetime.datetime.fromtimestamp(self._clock.wall_ns() / 1e9, datetime.UTC)

    def _check_form(self, cert: x509.Certificate, application_uri: str) -> None:
        now = self._now()
        if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
            raise ServiceError(ua.StatusCodes.BadCertificateTimeInvalid)
        if application_uri and application_uri_of(cert) != application_uri:
            try:
                san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName)
                uris = san.value.get_values_for_type(x509.UniformResourceIdentifier)
            except x509.ExtensionNotFound:
                uris = []
            if application_uri not in uris:
                raise ServiceError(ua.StatusCodes.BadCertificateUriInvalid)

    async def check(self, der: bytes, application_uri: str, peer: str) -> None:
        """Accept a trusted certificate; file and refuse an unknown one (sim: trust it)."""
        try:
            cert = x509.load_der_x509_certificate(der)
        except ValueError as err:
            raise ServiceError(ua.StatusCodes.BadCertificateInvalid) from err
        self._check_form(cert, application_uri)
        if self._store.is_trusted(der):
            return
        thumbprint = thumbprint_of(der)
        subject = cert.subject.rfc4514_string()
        if self._sim and self._store.state_of(thumbprint) is None:
            self._store.record_seen(der, "trusted")
            log.warning(
                "sim: trusted the client certificate %s (%s) from %s on first use",
                thumbprint,
                subject,
                peer,
            )
            await self._ledger.note(
                "opcua.cert_trusted_on_first_use",
                "ok",
                parameters={"thumbprint": thumbprint, "subject": subject, "peer": peer},
            )
            return
        if self._store.record_seen(der, "rejected"):
            log.warning(
                "refused the unknown client certificate %s (%s) from %s; "
                "`cell certs trust %s` trusts it",
                thumbprint,
                subject,
                peer,
                thumbprint[:16],
            )
            await self._ledger.note(
                "opcua.cert_rejected_unknown",
                "refused",
                parameters={"thumbprint": thumbprint, "subject": subject, "peer": peer},
            )
        raise ServiceError(ua.StatusCodes.BadCertificateUntrusted)

    async def recheck(self, cert: x509.Certificate, description: Any) -> None:
        """asyncua's own CreateSession hook: trusted already, or refused; no side effects."""
        der = cert.public_bytes(Encoding.DER)
        self._check_form(cert, str(description.ApplicationUri or ""))
        if not self._store.is_trusted(der):
            raise ServiceError(ua.StatusCodes.BadCertificateUntrusted)


# ----------------------------------------------------------------------------- ledger


@dataclass
class _Ledger:
    """Best-effort entries in the audit ledger, bounded in time; a failure is logged."""

    record: Recorder | None
    clock: Clock
    failures: int = field(default=0)

    async def note(
        self,
        action: str,
        result: str,
        person: str = "",
        parameters: dict[str, object] | None = None,
    ) -> None:
        if self.record is None:
            return
        draft = AuditEntryDraft(action, result, person, dict(parameters or {}))
        try:
            await _within(self.clock, LEDGER_TIMEOUT_S, self.record(draft))
        except Exception as err:
            self.failures += 1
            log.error("the ledger did not take %s for %r: %s", action, person, err)


async def ledger_trust_changes(store: CertificateStore, record: Recorder) -> int:
    """Copy `cell certs trust|reject` changes from the outbox into the ledger; how many."""
    copied = 0
    for change in store.pending_changes():
        await record(
            AuditEntryDraft(
                action=change.action,
                result="ok",
                parameters={
                    "thumbprint": change.thumbprint,
                    "subject": change.subject,
                    "by": change.by,
                    "at_ns": change.at_ns,
                    "file": change.path.name,
                },
            )
        )
        store.mark_ledgered(change)
        copied += 1
    return copied


async def follow_trust_store(
    settings: Settings, record: Recorder, clock: Clock, period_s: float = TRUST_STORE_PERIOD_S
) -> None:
    """Run for the life of the service: ledger the trust-store outbox every `period_s`."""
    store = CertificateStore(settings.state_path)
    failing = False
    while True:
        try:
            copied = await ledger_trust_changes(store, record)
            if copied:
                log.info("ledgered %d trust-store change(s) made by `cell certs`", copied)
            if failing:
                log.info("the trust-store outbox reaches the ledger again")
            failing = False
        except Exception as err:
            if not failing:
                log.error("cannot ledger the trust-store outbox (will retry): %s", err)
            failing = True
        await clock.sleep(period_s)


# ----------------------------------------------------------------------------- read-ahead


class _Activation:
    """The async half of session activation and creation, run before asyncua's sync half."""

    def __init__(
        self,
        iserver: Any,
        identity: IdentityPort,
        certificates: _ClientCertificates,
        cert_users: dict[str, CertificateUser],
        store: CertificateStore,
        sim: bool,
        clock: Clock,
        ledger: _Ledger,
    ) -> None:
        self._iserver = iserver
        self._identity = identity
        self._certificates = certificates
        self._cert_users = cert_users
        self._store = store
        self._sim = sim
        self._clock = clock
        self._ledger = ledger

    def install(self, transport: Any) -> None:
        """Wrap the new connection's processor; close the connection when that is impossible."""
        processor = getattr(transport.get_protocol(), "processor", None)
        original = getattr(processor, "process_message", None)
        if processor is None or original is None or not hasattr(processor, "_connection"):
            log.error("cannot secure a new OPC UA connection (asyncua changed?); closing it")
            transport.close()
            return
        processor.process_message = functools.partial(self._process, processor, original)

    async def _process(self, processor: Any, original: Any, seqhdr: Any, body: Any) -> Any:
        try:
            peek = body.copy()
            typeid = nodeid_from_binary(peek)
            if typeid not in (_CREATE_SESSION, _ACTIVATE_SESSION):
                return await original(seqhdr, body)
            header = struct_from_binary(ua.RequestHeader, peek)
        except Exception:
            return await original(seqhdr, body)  # asyncua answers a malformed request itself
        peer = _peer(processor)
        if typeid == _CREATE_SESSION:
            try:
                await self._check_channel(processor, peek, peer)
            except ServiceError as err:
                return _fault(processor, header, seqhdr, err.code)
            result = await original(seqhdr, body)
            if isinstance(processor.session, _MesSession):
                processor.session.channel_certificate = _channel_certificate(processor)
            return result
        refusal = self._activation_refusal(processor, header)
        if refusal is not None:
            return _fault(processor, header, seqhdr, refusal)
        session = processor.session or self._iserver.lookup_external_session(
            header.AuthenticationToken
        )
        before = _mes_user_of(getattr(session, "user", None))
        verdict = await self._verdict(processor, header, peek, peer)
        token = _VERDICT.set(verdict)
        try:
            result = await original(seqhdr, body)
        finally:
            _VERDICT.reset(token)
            await self._end_unused(processor.session or session, before, verdict)
        await self._note_outcome(processor, verdict, peer)
        return result

    async def _end_unused(self, session: Any, before: MesUser | None, verdict: _Verdict) -> None:
        """Log out the kept identity sessions an activation left without an OPC UA session:
        the verdict's when it was not taken, the previous user's when another one was."""
        now = _mes_user_of(getattr(session, "user", None))
        end = _EndIdentity(self._identity, self._clock)
        if verdict.user is not None and verdict.user is not now:
            await end(verdict.user)
        if before is not None and before is not now:
            await end(before)

    def _activation_refusal(self, processor: Any, header: Any) -> int | None:
        """Why an ActivateSession must not even be looked at, or None."""
        mode = processor._connection.security_policy.Mode
        if mode != ua.MessageSecurityMode.SignAndEncrypt and not (
            self._sim and mode == ua.MessageSecurityMode.None_
        ):
            return int(ua.StatusCodes.BadSecurityModeRejected)
        session = processor.session or self._iserver.lookup_external_session(
            header.AuthenticationToken
        )
        # A session moves to a new channel (a reconnect) only with the certificate it was
        # created with: the channel's certificate is what the trust store vouched for.
        if isinstance(session, _MesSession) and (
            session.channel_certificate != _channel_certificate(processor)
        ):
            return int(ua.StatusCodes.BadSecurityChecksFailed)
        return None

    async def _check_channel(self, processor: Any, peek: Any, peer: str) -> None:
        policy = processor._connection.security_policy
        if policy.Mode == ua.MessageSecurityMode.None_:
            # asyncua opens a NoSecurity channel whatever is offered (for GetEndpoints) and
            # leaves refusing a session on it to the client; refuse it here outside --sim.
            if not self._sim:
                raise ServiceError(ua.StatusCodes.BadSecurityModeRejected)
            return
        if policy.Mode != ua.MessageSecurityMode.SignAndEncrypt:
            raise ServiceError(ua.StatusCodes.BadSecurityModeRejected)
        params = struct_from_binary(ua.CreateSessionParameters, peek)
        channel_cert = bytes(policy.peer_certificate or b"")
        if not channel_cert or (
            params.ClientCertificate and bytes(params.ClientCertificate) != channel_cert
        ):
            raise ServiceError(ua.StatusCodes.BadCertificateInvalid)
        uri = str(params.ClientDescription.ApplicationUri or "")
        await self._certificates.check(channel_cert, uri, peer)

    async def _verdict(self, processor: Any, header: Any, peek: Any, peer: str) -> _Verdict:
        try:
            params = struct_from_binary(ua.ActivateSessionParameters, peek)
        except Exception:
            return _Verdict("other", None, "unreadable ActivateSession")
        session = processor.session or self._iserver.lookup_external_session(
            header.AuthenticationToken
        )
        token = params.UserIdentityToken
        encrypted = (
            processor._connection.security_policy.Mode == ua.MessageSecurityMode.SignAndEncrypt
        )
        if isinstance(token, ua.UserNameIdentityToken):
            name = str(token.UserName or "")
            if not encrypted:
                return _Verdict(
                    "username",
                    None,
                    "a password is never accepted over an unencrypted channel",
                    username=name,
                )
            if session is None:
                return _Verdict("username", None, "no such session", username=name)
            try:
                username, password = self._iserver.decrypt_user_token(session, token)
            except Exception:
                return _Verdict("username", None, "unreadable user token", username=name)
            user, reason = await self._password_user(str(username), str(password), peer)
            return _Verdict(
                "username",
                user,
                reason,
                username=str(username),
                password_sha256=hashlib.sha256(str(password).encode()).digest(),
            )
        if isinstance(token, ua.X509IdentityToken):
            if not encrypted:
                return _Verdict(
                    "certificate", None, "a user certificate needs an encrypted channel"
                )
            return self._certificate_verdict(session, token, params, peer)
        if isinstance(token, ua.AnonymousIdentityToken) or (
            isinstance(token, ua.ExtensionObject) and token.TypeId == ua.NodeId(ua.ObjectIds.Null)
        ):
            if self._sim:
                return _Verdict("anonymous", replace(ANONYMOUS, terminal=f"opcua:{peer}"))
            return _Verdict("anonymous", None, "anonymous access is off outside --sim")
        return _Verdict("other", None, "unsupported identity token")

    def _certificate_verdict(self, session: Any, token: Any, params: Any, peer: str) -> _Verdict:
        der = bytes(token.CertificateData or b"")
        if session is None or not der:
            return _Verdict("certificate", None, "no certificate")
        try:
            # asyncua checks this signature again; checking it here first means nobody is
            # named as the user before they proved they hold the certificate's key.
            self._iserver.verify_x509_token(session, token, params.UserTokenSignature)
            cert = x509.load_der_x509_certificate(der)
        except Exception:
            return _Verdict("certificate", None, "the user certificate signature is wrong")
        thumbprint = thumbprint_of(der)
        entry = self._cert_users.get(thumbprint)
        if entry is None:
            return _Verdict("certificate", None, f"certificate {thumbprint} is not a user")
        if self._store.state_of(thumbprint) == "rejected":
            return _Verdict("certificate", None, f"certificate {thumbprint} is rejected")
        now = datetime.datetime.fromtimestamp(self._clock.wall_ns() / 1e9, datetime.UTC)
        if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
            return _Verdict("certificate", None, f"certificate {thumbprint} is not valid now")
        user = MesUser(entry.name, frozenset({entry.role}), "certificate", f"opcua:{peer}")
        return _Verdict("certificate", user, certificate=der)

    async def _password_user(
        self, username: str, password: str, peer: str
    ) -> tuple[MesUser | None, str]:
        try:
            result = await _within(
                self._clock,
                LOGIN_TIMEOUT_S,
                self._identity.login(username, password, f"opcua:{peer}"),
            )
        except TimeoutError:
            log.error("the identity service did not answer a login within %s s", LOGIN_TIMEOUT_S)
            return None, "the identity service did not answer in time"
        except Exception as err:
            log.error("the identity service failed a login: %s", err)
            return None, "the identity service is not available"
        if not result.ok or result.session is None:
            return None, result.reason or "refused by the identity service"
        session = result.session
        roles = session.roles & OPCUA_ROLES
        # Kept only for users who may act on alarms: the alarm service verifies it itself.
        keep = bool(roles & ALARM_ACK_ROLES)
        if not keep:
            try:
                await _within(self._clock, LOGIN_TIMEOUT_S, self._identity.logout(session.token))
            except Exception as err:
                log.warning("could not close the identity session of %r: %s", session.username, err)
        if not roles:
            return None, "the account has no OPC UA role (mes, viewer or admin)"
        token = session.token if keep else ""
        return MesUser(session.username, roles, "password", f"opcua:{peer}", token), ""

    async def _note_outcome(self, processor: Any, verdict: _Verdict, peer: str) -> None:
        session = processor.session
        activated = (
            session is not None
            and session.state == SessionState.Activated
            and verdict.user is not None
            and _mes_user_of(session.user) is verdict.user
        )
        name = verdict.user.name if verdict.user else verdict.username
        if activated and verdict.user is not None:
            log.info(
                "OPC UA session for %s (%s) from %s",
                verdict.user.name,
                verdict.user.via,
                peer,
            )
            await self._ledger.note(
                "opcua.session_activated",
                "ok",
                person=verdict.user.name,
                parameters={
                    "via": verdict.user.via,
                    "roles": sorted(r.value for r in verdict.user.roles),
                    "peer": peer,
                },
            )
            return
        reason = verdict.reason or "refused"
        log.warning("OPC UA login refused for %r from %s: %s", name, peer, reason)
        await self._ledger.note(
            "opcua.login_refused",
            "refused",
            person=name[:64],
            parameters={"via": verdict.kind, "reason": reason, "peer": peer},
        )


async def follow_accounts(
    server: Server, identity: IdentityPort, clock: Clock, record: Recorder | None = None
) -> None:
    """Every `ACCOUNT_CHECK_S`, end the OPC UA sessions whose account no longer holds what it
    logged in with (`end_revoked_sessions`); runs until cancelled."""
    ledger = _Ledger(record, clock)
    while True:
        await clock.sleep(ACCOUNT_CHECK_S)
        await end_revoked_sessions(server, identity, clock, ledger)


async def end_revoked_sessions(
    server: Server, identity: IdentityPort, clock: Clock, ledger: _Ledger | None = None
) -> int:
    """End every password session whose account was disabled or whose OPC UA roles changed;
    how many were ended.

    Disabling an account ends its identity sessions at once, but an OPC UA session lives in
    this process and was authorised once, at activation. While the identity service does not
    answer, sessions are kept (and it is logged): a check that cannot be made ends nothing.
    """
    sessions = list(getattr(server.iserver, "_external_sessions", {}).values())
    roles_now: dict[str, frozenset[Role]] = {}
    ended = 0
    for session in sessions:
        user = _mes_user_of(getattr(session, "user", None))
        if user is None or user.via != "password" or session.state == SessionState.Closed:
            continue
        if user.name not in roles_now:
            try:
                roles = await _within(clock, LOGIN_TIMEOUT_S, identity.account_roles(user.name))
            except Exception as err:
                log.warning("cannot re-check the OPC UA account %r now: %s", user.name, err)
                continue
            roles_now[user.name] = roles & OPCUA_ROLES
        if roles_now[user.name] == user.roles:
            continue
        why = "disabled or without an OPC UA role" if not roles_now[user.name] else "roles changed"
        log.warning(
            "ending the OPC UA session of %s: the account is %s",
            user.name,
            why,
            extra={"user": user.name, "terminal": user.terminal},
        )
        await session.close_session(True)
        ended += 1
        if ledger is not None:
            await ledger.note(
                "opcua.session_ended",
                "ok",
                person=user.name,
                parameters={"reason": why, "terminal": user.terminal},
            )
    return ended


def _channel_certificate(processor: Any) -> bytes:
    return bytes(processor._connection.security_policy.peer_certificate or b"")


def _peer(processor: Any) -> str:
    name = getattr(processor, "name", None)
    if isinstance(name, tuple) and name:
        return str(name[0])
    return str(name or "unknown")


def _fault(processor: Any, header: Any, seqhdr: Any, code: int) -> bool:
    response = ua.ServiceFault()
    response.ResponseHeader.ServiceResult = ua.StatusCode(code)
    processor.send_response(header.RequestHandle, seqhdr, response)
    return True


class _Connections(list[Any]):
    """`iserver.asyncio_transports`, which asyncua appends each new connection's transport to."""

    def __init__(self, existing: list[Any], on_new: Callable[[Any], None]) -> None:
        super().__init__(existing)
        self._on_new = on_new

    def append(self, transport: Any) -> None:
        super().append(transport)
        try:
            self._on_new(transport)
        except Exception:
            log.exception("cannot secure a new OPC UA connection; closing it")
            transport.close()


# ----------------------------------------------------------------------------- configure


def _server_certificate(store: CertificateStore, settings: Settings, clock: Clock) -> Path:
    if not store.has_server_certificate():
        if not settings.sim:
            raise SecurityConfigError(
                f"the OPC UA server has no certificate in {store.own_dir}: "
                f"run `cell certs init --state-dir {settings.state_dir}`"
            )
        hosts = [settings.opcua_host]
        info = store.create_server_certificate(
            application_uri=f"urn:cell-supervisor:{settings.cell_name}:mes:sim", hostnames=hosts
        )
        log.warning("sim: created the OPC UA server certificate %s", info.thumbprint)
    info = store.server_certificate()
    now = datetime.datetime.fromtimestamp(clock.wall_ns() / 1e9, datetime.UTC)
    if not info.valid_at(now):
        message = (
            f"the OPC UA server certificate {info.thumbprint} is not valid now "
            f"(valid {info.not_before:%Y-%m-%d} to {info.not_after:%Y-%m-%d}): "
            "renew it with `cell certs init --force`"
        )
        if not settings.sim:
            raise SecurityConfigError(message)
        log.error(message)
    elif info.not_after - now < datetime.timedelta(days=30):
        log.warning(
            "the OPC UA server certificate expires on %s: renew it with `cell certs init --force`",
            f"{info.not_after:%Y-%m-%d}",
        )
    return store.server_cert_path


def _lower_limits(server: Server, session_timeout_s: int) -> None:
    iserver = server.iserver
    iserver.max_session_timeout_ms = session_timeout_s * 1000
    iserver.min_session_timeout_ms = 5_000
    iserver.max_connections = 32
    iserver.max_pending_activation_seconds = 10.0
    # asyncua's own client sends up to 100 requests at once (load_data_type_definitions).
    iserver.max_pending_messages_per_connection = 128
    iserver.max_subscriptions = 64
    iserver.max_lifetime_count = 600
    iserver.max_keep_alive_count = 200
    iserver.max_monitored_item_queue_size = 1_000
    iserver.max_unacked_messages_per_subscription = 200
    # 4 MiB a message in 64 KiB chunks: JobOrderList answers are far smaller (issue #1962).
    server.limits = TransportLimits(
        max_recv_buffer=65535,
        max_send_buffer=65535,
        max_chunk_count=64,
        max_message_size=4 * 1024 * 1024,
    )


def _endpoint_filter(original: Callable[[Any], None]) -> Callable[[Any], None]:
    """On a NoSecurity endpoint offer the anonymous token only (passwords need encryption)."""

    def add_endpoint(endpoint: Any) -> None:
        if endpoint.SecurityMode == ua.MessageSecurityMode.None_:
            endpoint.UserIdentityTokens = [
                t for t in endpoint.UserIdentityTokens if t.TokenType == ua.UserTokenType.Anonymous
            ]
        original(endpoint)

    return add_endpoint


async def configure_security(
    server: Server,
    settings: Settings,
    identity: IdentityPort,
    *,
    record: Recorder | None = None,
    clock: Clock | None = None,
) -> None:
    """Lock the server down as the module docstring says; call between init() and start()."""
    clock = clock or SystemClock()
    store = CertificateStore(settings.state_path)
    try:
        store.ensure_folders()
        cert_path = _server_certificate(store, settings, clock)
    except CertificateError as err:
        raise SecurityConfigError(str(err)) from err
    await server.load_certificate(str(cert_path))
    await server.load_private_key(str(store.server_key_path))
    uri = application_uri_of(server.iserver.certificate)
    if uri:
        await server.set_application_uri(uri)
    cert_users = certificate_users(settings)
    ledger = _Ledger(record, clock)
    certificates = _ClientCertificates(store, settings.sim, clock, ledger)

    iserver = server.iserver
    iserver.user_manager = _MesUserManager()
    server.allow_remote_admin(False)
    iserver.certificate_validator = certificates.recheck
    ruleset = _MesRuleset(iserver.aspace)
    iserver.create_session = functools.partial(
        _create_session, iserver, ruleset, _EndIdentity(identity, clock)
    )
    iserver.add_endpoint = _endpoint_filter(iserver.add_endpoint)
    activation = _Activation(
        iserver, identity, certificates, cert_users, store, settings.sim, clock, ledger
    )
    iserver.asyncio_transports = _Connections(iserver.asyncio_transports, activation.install)

    policies = list(_SECURE_POLICIES)
    tokens: list[type] = [ua.UserNameIdentityToken]
    if cert_users:
        tokens.append(ua.X509IdentityToken)
    if settings.sim:
        policies.insert(0, ua.SecurityPolicyType.NoSecurity)
        tokens.append(ua.AnonymousIdentityToken)
    server.set_security_policy(policies, permission_ruleset=ruleset)
    server.set_identity_tokens(tokens)
    _lower_limits(server, settings.opcua_session_timeout_s)

    if record is not None:
        try:
            copied = await ledger_trust_changes(store, record)
            if copied:
                log.info("ledgered %d trust-store change(s) made by `cell certs`", copied)
        except Exception as err:
            log.error("cannot ledger the trust-store outbox yet (will retry): %s", err)
    log.info(
        "OPC UA security: %s; users by password%s%s; %d trusted client certificate(s)",
        ", ".join(p.name for p in policies),
        ", certificate" if cert_users else "",
        ", anonymous read-only (sim)" if settings.sim else "",
        sum(1 for i in store.listing() if i.state == "trusted"),
    )


def _create_session(
    iserver: Any,
    rules: _MesRuleset,
    end_identity: _EndIdentity,
    name: str,
    user: Any = None,
    external: bool = False,
) -> InternalSession:
    """`InternalServer.create_session`, making sessions of our own class."""
    session = _MesSession(
        iserver,
        iserver.aspace,
        iserver.subscription_service,
        name,
        user=user if user is not None else User(role=UserRole.Anonymous),
        external=external,
    )
    session.rules = rules
    session.end_identity = end_identity
    return session
