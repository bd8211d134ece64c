"""The read-ahead: the async half of session creation and activation, before asyncua's own.

Why the login is checked before asyncua asks for it: asyncua 2.1.0's `UserManager.get_user` is
synchronous (`InternalSession.activate_session` calls it, and `UaProcessor` calls that without
awaiting), but the identity service is another process reached through a capability. So each
connection's `UaProcessor.process_message` is wrapped when the connection is made: an
ActivateSession request is read ahead (from a copy of the buffer), the password is checked with
`Identity.login(..., terminal="opcua:<client address>", source=...)` bounded by a timeout (the
source, `opcua:<channel certificate thumbprint>@<client address>`, is what the identity service
counts failed logins by, so a flood from one client never locks the account for another), and
the verdict is
handed to `get_user` through a context variable of that request. A CreateSession request on a
secured channel has the channel's certificate checked against the trust store there too (asyncua
checks only the certificate a client chooses to repeat in CreateSession). When the wrap cannot be
installed the connection is closed: without it nobody could log in anyway.

The verdict of the read-ahead (`_Verdict`) is applied by `_MesUserManager.get_user`, which
refuses whatever it did not vouch for; every activation, taken or refused, is logged and
ledgered.
"""

from __future__ import annotations

import contextvars
import datetime
import functools
import hashlib
import hmac
import logging
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Literal

from asyncua import ua
from asyncua.common.utils import ServiceError
from asyncua.crypto.permission_rules import User, UserRole
from asyncua.server.internal_session import SessionState
from asyncua.server.user_managers import UserManager
from asyncua.ua.ua_binary import nodeid_from_binary, struct_from_binary
from cryptography import x509

from cell import Clock
from cell._certs import CertificateStore, thumbprint_of
from cell._waits import within
from gateways.mes._securityledger import _Ledger
from gateways.mes._sessions import _EndIdentity, _mes_user_of, _MesSession, _UaUser
from gateways.mes._slots import refused_by_session_cap
from gateways.mes._truststore import _ClientCertificates
from gateways.mes._users import (
    ALARM_ACK_ROLES,
    ANONYMOUS,
    JOB_ROLES,
    LOGIN_TIMEOUT_S,
    OPCUA_ROLES,
    CertificateUser,
    IdentityPort,
    MesUser,
)

log = logging.getLogger(__name__)

_CREATE_SESSION = ua.NodeId(ua.ObjectIds.CreateSessionRequest_Encoding_DefaultBinary)
_ACTIVATE_SESSION = ua.NodeId(ua.ObjectIds.ActivateSessionRequest_Encoding_DefaultBinary)


@dataclass(frozen=True, slots=True)
class _Verdict:
    """What the read-ahead of one ActivateSession decided, for `get_user` to apply."""

    kind: Literal["username", "certificate", "anonymous", "other"]
    user: MesUser | None
    reason: str = ""
    username: str = ""
    password_sha256: bytes = b""
    certificate: bytes = b""
    checked: bool = False  # the identity service checked the password (and logs its refusals)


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
            source = _login_source(processor, peer)
            user, reason, checked = await self._password_user(
                str(username), str(password), peer, source
            )
            return _Verdict(
                "username",
                user,
                reason,
                username=str(username),
                password_sha256=hashlib.sha256(str(password).encode()).digest(),
                checked=checked,
            )
        if isinstance(token, ua.X509IdentityToken):
            if not encrypted:
                return _Verdict(
                    "certificate", None, "a user certificate needs an encrypted channel"
                )
            verdict = self._certificate_verdict(session, token, params, peer)
            return await self._with_certificate_session(verdict, peer)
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

    async def _with_certificate_session(self, verdict: _Verdict, peer: str) -> _Verdict:
        """A certificate user who may change jobs gets an identity session, which the identity
        service opens on this gateway's word (never for an account's name, never beyond mes);
        the jobs service resolves the person from it. Refused when it cannot be opened."""
        user = verdict.user
        if user is None or not user.may_change_jobs:
            return verdict
        role = next(iter(user.roles))
        thumbprint = thumbprint_of(verdict.certificate)
        try:
            result = await within(
                self._clock,
                LOGIN_TIMEOUT_S,
                self._identity.open_certificate_session(
                    user.name, role, thumbprint, f"opcua:{peer}"
                ),
            )
        except Exception as err:
            log.error("the identity service did not open a certificate session: %s", err)
            return _Verdict("certificate", None, "the identity service is not available")
        if not result.ok or result.session is None:
            return _Verdict("certificate", None, result.reason or "no identity session")
        return replace(verdict, user=replace(user, identity_token=result.session.token))

    async def _password_user(
        self, username: str, password: str, peer: str, source: str
    ) -> tuple[MesUser | None, str, bool]:
        """The user a password logs in, or why not, and whether the refusal is the identity
        service's (which logs its refusals itself, once a minute per source)."""
        try:
            result = await within(
                self._clock,
                LOGIN_TIMEOUT_S,
                self._identity.login(username, password, f"opcua:{peer}", source),
            )
        except TimeoutError:
            log.error("the identity service did not answer a login within %s s", LOGIN_TIMEOUT_S)
            return None, "the identity service did not answer in time", False
        except Exception as err:
            log.error("the identity service failed a login: %s", err)
            return None, "the identity service is not available", False
        if not result.ok or result.session is None:
            return None, result.reason or "refused by the identity service", True
        session = result.session
        roles = session.roles & OPCUA_ROLES
        # Kept for users who may act on jobs or alarms: the jobs and alarm services resolve the
        # person from it themselves.
        keep = bool(roles & (ALARM_ACK_ROLES | JOB_ROLES))
        if not keep:
            try:
                await within(self._clock, LOGIN_TIMEOUT_S, self._identity.logout(session.token))
            except Exception as err:
                log.warning("could not close the identity session of %r: %s", session.username, err)
        if not roles:
            return None, "the account has no OPC UA role (mes, viewer or admin)", False
        token = session.token if keep else ""
        return MesUser(session.username, roles, "password", f"opcua:{peer}", token), "", True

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
        if refused_by_session_cap():
            # The credentials were right; the cap refused the session and the slots log that
            # once a minute per client with counts (a ledger entry each would let a holder of
            # valid credentials fill the ledger by retrying).
            log.debug("OPC UA session for %r from %s refused: session cap", name, peer)
            return
        reason = verdict.reason or "refused"
        if verdict.kind == "username" and verdict.checked:
            # The identity service logs its refusals once a minute per source with counts; a
            # line here for each would let a flood of guesses flood the log.
            log.debug("OPC UA login refused for %r from %s: %s", name, peer, reason)
        else:
            log.warning("OPC UA login refused for %r from %s: %s", name, peer, reason)
        await self._ledger.note(
            "opcua.login_refused",
            "refused",
            person=name[:64],
            parameters={"via": verdict.kind, "reason": reason, "peer": peer},
        )


def _channel_certificate(processor: Any) -> bytes:
    return bytes(processor._connection.security_policy.peer_certificate or b"")


def _login_source(processor: Any, peer: str) -> str:
    """Where a login comes from, as failed logins are counted: the client's channel certificate
    (its thumbprint's first 16 hex digits) at its address, or the address alone without one."""
    certificate = _channel_certificate(processor)
    if not certificate:
        return f"opcua:{peer}"
    return f"opcua:{thumbprint_of(certificate)[:16]}@{peer}"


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
