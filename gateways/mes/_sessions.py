"""The asyncua hooks that apply this gateway's decisions to every session and request.

`_MesSession` (made by `_create_session`) runs each Call with its caller in `current_user()`,
refuses Write, logs out the identity session it kept when it closes, and asks the slots
(gateways/mes/_slots.py) before it is activated or creates a subscription; `_MesRuleset` lets
through the read requests and only the calls `may_call` or `may_acknowledge` allow; the
NoSecurity endpoint offers the anonymous token only (`_endpoint_filter`). `_UaUser` is asyncua's
user record with the `MesUser` the activation (gateways/mes/_activation.py) decided on.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from asyncua import ua
from asyncua.crypto.permission_rules import PermissionRuleset, User, UserRole
from asyncua.server.internal_session import InternalSession, SessionState
from asyncua.ua.ua_binary import struct_from_binary

from cell import Clock
from cell._waits import within
from gateways.mes._slots import Slots, activating, done_activating
from gateways.mes._users import (
    _CALLER,
    LOGIN_TIMEOUT_S,
    IdentityPort,
    MesUser,
    may_acknowledge,
    may_call,
)

log = logging.getLogger(__name__)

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


@dataclass
class _UaUser(User):  # type: ignore[misc]
    """asyncua's user record, carrying the MesUser this gateway decided on."""

    mes: MesUser | None = None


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
    # The caps on sessions and subscriptions; None: no caps (never so in the gateway).
    slots: Slots | None = None

    def activate_session(self, params: Any, peer_certificate: bytes | None) -> Any:
        # The user manager checks the session cap for the user it vouches for, and needs to
        # know which session that is (asyncua passes it only the token).
        token = activating(self)
        try:
            return super().activate_session(params, peer_certificate)
        finally:
            done_activating(token)

    async def create_subscription(
        self, params: Any, callback: Any, request_callback: Any = None
    ) -> Any:
        if self.slots is not None:
            self.slots.check_subscription(self)  # raises BadTooManySubscriptions
        return await super().create_subscription(params, callback, request_callback)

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
            await within(self.clock, LOGIN_TIMEOUT_S, self.identity.logout(user.identity_token))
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


def _endpoint_filter(original: Callable[[Any], None]) -> Callable[[Any], None]:
    """On a NoSecurity endpoint offer the anonymous token only (passwords need encryption)."""

    def add_endpoint(endpoint: Any) -> None:
        if endpoint.SecurityMode == ua.MessageSecurityMode.None_:
            endpoint.UserIdentityTokens = [
                t for t in endpoint.UserIdentityTokens if t.TokenType == ua.UserTokenType.Anonymous
            ]
        original(endpoint)

    return add_endpoint


def _create_session(
    iserver: Any,
    rules: _MesRuleset,
    end_identity: _EndIdentity,
    slots: Slots | None,
    name: Any,
    user: Any = None,
    external: bool = False,
) -> InternalSession:
    """`InternalServer.create_session`, making sessions of our own class.

    `name` is the connection's peer address and port. A session this connection created before
    and never activated is dropped: asyncua's processor keeps only its newest one, so the older
    one would stay registered for ever (it is never activated, so no timeout ends it), and
    CreateSession in a loop would fill the server."""
    if external:
        _drop_superseded(iserver, name)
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
    session.slots = slots
    return session


def _drop_superseded(iserver: Any, name: Any) -> None:
    """Close the never-activated sessions created on the connection `name` (asyncua 2.1.0:
    closing one has nothing to await: no subscription, no timeout task, no identity session)."""
    sessions = getattr(iserver, "_external_sessions", {})
    for session in list(sessions.values()):
        if session.name == name and session.state == SessionState.Created:
            session.state = SessionState.Closed
            iserver.unregister_external_session(session)
