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
      (`iserver.max_session_timeout_ms`), and lowered connection, subscription and
      monitored-item limits (notes/opcua-asyncua.md §6; the message and chunk limits are sized
      by gateways/mes/_transport.py);
    - a permission ruleset: Read, Browse, subscriptions and monitored items for every logged-in
      user; Call only as `may_call` allows; Write, HistoryUpdate, AddNodes, DeleteNodes,
      AddReferences, DeleteReferences and TransferSubscriptions refused for everyone. A refusal
      is a ServiceFault BadUserAccessDenied for the whole request (asyncua's way);
    - slots per client (gateways/mes/_slots.py): a connection that sends no Hello within 2 s
      is closed, connections still opening are capped apart from sessions, and sessions and
      subscriptions are capped per client certificate, per user and server-wide with room
      reserved for role `mes` (BadTooManySessions, BadTooManySubscriptions); anonymous
      sessions of `--sim` hold 2 subscriptions together.

    `identity` is anything with `login(username, password, terminal, source) -> LoginResult`,
    `logout(token)` and `account_roles(username)`: `cell.IdentityClient` in the service.
    `record` (the service's ledger recorder) receives `opcua.session_activated`,
    `opcua.login_refused`, `opcua.cert_rejected_unknown` and `opcua.cert_trusted_on_first_use`
    entries, and the command line's trust changes found in the outbox at start. Keep following
    that outbox with
    `follow_trust_store(settings, record, clock)` as a task of the service.

`follow_accounts(server, identity, clock, record=None)`
    A task of the service: every `ACCOUNT_CHECK_S` (5 s) each open password session is checked
    against its account (`identity.account_roles`) and its kept identity session
    (`identity.check`); a session whose account was disabled, whose OPC UA roles changed or
    whose identity session ended is closed (`opcua.session_ended` in the ledger), so the client's
    next request fails and its reconnect logs in afresh. X.509 and anonymous users are
    configured, not accounts: only an X.509 user's kept identity session is re-checked.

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
    The identity service's session token of a user who may change jobs or acknowledge alarms,
    kept for the OPC UA session's life and sent with every job and alarm call
    (`Actor.session`), so the jobs and alarm services resolve the person and roles themselves
    (never from the name this gateway writes); "" for every other user (their identity session
    is closed at once). For a password user it is the session the login opened; for an X.509
    user who may change jobs, the identity service opens one through `CertificateSessions` on
    this gateway's word (only it sees the token signature), never for a name that is an
    account and never beyond `mes`. It is logged out when the OPC UA session closes (by the
    client or by the session timeout), when the session is activated for another user, and at
    once when the activation fails; the account re-check keeps it alive meanwhile.

The places where this module hooks into asyncua 2.1.0, each covered by the tests (re-check them
on every asyncua upgrade): `iserver.asyncio_transports` (to wrap each new connection's
processor), `iserver.create_session` (sessions of our class: Call with `current_user()`, Write
refused, the channel certificate remembered so a session moves to another channel only with the
same certificate), `iserver.add_endpoint` (the NoSecurity endpoint offers no password token),
`iserver.user_manager` (wrapped by the session cap) and `iserver.certificate_validator`; the
slots' own hooks are listed in gateways/mes/_slots.py. asyncua opens a NoSecurity channel
for anyone (discovery needs one); outside `--sim` a session on it is refused (BadSecurityMode
Rejected) by the server, not only by a well-behaved client.

Roles over OPC UA: only `mes`, `viewer` and `admin` accounts may log in; operators and
supervisors are console people and are refused here, as the console refuses MES-only accounts.
The identity session opened to check the password is closed at once (the OPC UA session is this
gateway's, and the identity service keeps the login in the ledger), except for users who may
change jobs or acknowledge alarms: theirs is kept as `MesUser.identity_token` (above). The
account re-check (every 5 s) also checks that session, which refreshes its inactivity timer;
once it has ended (its 12 h absolute expiry, a logout, an approval-service restart for a
certificate user's) the OPC UA session is closed and the client's reconnect logs in afresh.
Sessions still open when the server stops are not logged out; the identity service expires them.

Where the parts live: users, roles and the caller in gateways/mes/_users.py; the client
certificates and the trust-store outbox in gateways/mes/_truststore.py; the session class, the
permission ruleset and the endpoint filter in gateways/mes/_sessions.py; the read-ahead of
CreateSession and ActivateSession (and why it exists) in gateways/mes/_activation.py; the
account re-check in gateways/mes/_accounts.py; the ledger entries and time bounds in
gateways/mes/_securityledger.py. This module loads the server's own certificate and wires the
rest into asyncua (`configure_security`).
"""

from __future__ import annotations

import datetime
import functools
import logging
from pathlib import Path
from typing import Any

from asyncua import Server, ua

from cell import Clock, ServiceStartError, Settings, SystemClock
from cell._certs import CertificateError, CertificateStore, application_uri_of
from gateways.mes._activation import _Activation, _Connections, _MesUserManager
from gateways.mes._securityledger import Recorder, _Ledger
from gateways.mes._sessions import _create_session, _EndIdentity, _endpoint_filter, _MesRuleset
from gateways.mes._slots import SlotCaps, Slots, _SlotUserManager
from gateways.mes._truststore import _ClientCertificates, ledger_trust_changes
from gateways.mes._users import IdentityPort, certificate_users

log = logging.getLogger(__name__)

_SECURE_POLICIES = [
    ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt,
    ua.SecurityPolicyType.Aes256Sha256RsaPss_SignAndEncrypt,
]


class SecurityConfigError(ServiceStartError):
    """The OPC UA server cannot be secured as configured; the message says what to do."""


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


def _new_connection(slots: Slots, activation: _Activation, transport: Any) -> None:
    """Each new connection: the slots admit it (or close it), then the read-ahead wraps it."""
    slots.admit(transport)
    if not transport.is_closing():
        activation.install(transport)


def _lower_limits(server: Server, session_timeout_s: int, caps: SlotCaps) -> None:
    iserver = server.iserver
    iserver.max_session_timeout_ms = session_timeout_s * 1000
    iserver.min_session_timeout_ms = 5_000
    # asyncua's own cap counts every connection; the slots keep the opening ones and the
    # sessions apart (gateways/mes/_slots.py), so this one only bounds their sum.
    iserver.max_connections = caps.connections_max
    iserver.max_pending_activation_seconds = 10.0
    # asyncua's own client sends up to 100 requests at once (load_data_type_definitions).
    iserver.max_pending_messages_per_connection = 128
    iserver.max_subscriptions = caps.subscriptions_max
    iserver.max_lifetime_count = 600
    iserver.max_keep_alive_count = 200
    iserver.max_monitored_item_queue_size = 1_000
    iserver.max_unacked_messages_per_subscription = 200
    # The transport limits (message size, chunks) are gateways/mes/_transport.py's.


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
    slots = Slots(iserver, SlotCaps(), clock)
    iserver.user_manager = _SlotUserManager(_MesUserManager(), slots)
    server.allow_remote_admin(False)
    iserver.certificate_validator = certificates.recheck
    ruleset = _MesRuleset(iserver.aspace)
    iserver.create_session = functools.partial(
        _create_session, iserver, ruleset, _EndIdentity(identity, clock), slots
    )
    iserver.add_endpoint = _endpoint_filter(iserver.add_endpoint)
    activation = _Activation(
        iserver, identity, certificates, cert_users, store, settings.sim, clock, ledger
    )
    iserver.asyncio_transports = _Connections(
        iserver.asyncio_transports, functools.partial(_new_connection, slots, activation)
    )

    policies = list(_SECURE_POLICIES)
    tokens: list[type] = [ua.UserNameIdentityToken]
    if cert_users:
        tokens.append(ua.X509IdentityToken)
    if settings.sim:
        policies.insert(0, ua.SecurityPolicyType.NoSecurity)
        tokens.append(ua.AnonymousIdentityToken)
    server.set_security_policy(policies, permission_ruleset=ruleset)
    server.set_identity_tokens(tokens)
    _lower_limits(server, settings.opcua_session_timeout_s, slots.caps)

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
    log.info("OPC UA caps: %s", slots.caps.describe())
