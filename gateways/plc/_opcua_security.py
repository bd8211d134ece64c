"""Security of the OPC UA PLC link: the client certificate, the pinned PLC certificate, the user.

Before each connection the link asks the PLC for its endpoints (GetEndpoints, the one request
OPC UA allows on an unsecured channel), picks a SignAndEncrypt endpoint of an accepted policy
(`auto`: Aes256_Sha256_RsaPss when offered, else Basic256Sha256) and checks the certificate
that endpoint names against the trust store of `cell.PlcCertificateStore`: exactly those
bytes must be in `<state_dir>/opcua/plc-pki/trusted/`. An unknown certificate is filed under
`rejected/` for `cell certs trust --plc THUMBPRINT` and the link refuses to connect; in `--sim`
it is trusted on first use. The session is then opened with that certificate pinned (asyncua
refuses a CreateSession answered with another one) and our client certificate, and a user
name and password when `[plc] opcua_user_file` names them (read once at start, never logged).

Every refusal is a `PlcSecurityError` whose message says what to do, for the link to log once.
"""

from __future__ import annotations

import datetime
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from asyncua import Client, ua
from asyncua.crypto import security_policies
from asyncua.ua.uaerrors import UaError

from cell import Clock
from cell._certs import (
    CertificateError,
    PlcCertificateStore,
    application_uri_of,
    describe,
    load_certificate_bytes,
    read_private_text,
)
from gateways.plc._errors import PlcSecurityError

_log = logging.getLogger(__name__)

# Strongest first: what `auto` prefers when the PLC offers both.
_POLICIES: dict[str, type[security_policies.SecurityPolicy]] = {
    "Aes256_Sha256_RsaPss": security_policies.SecurityPolicyAes256Sha256RsaPss,
    "Basic256Sha256": security_policies.SecurityPolicyBasic256Sha256,
}
# Session refusals that mean the PLC does not accept us (certificate or user), not a fault.
REFUSED_BY_PLC = frozenset(
    {
        ua.StatusCodes.BadCertificateUntrusted,
        ua.StatusCodes.BadCertificateInvalid,
        ua.StatusCodes.BadCertificateRevoked,
        ua.StatusCodes.BadCertificateTimeInvalid,
        ua.StatusCodes.BadCertificateUriInvalid,
        ua.StatusCodes.BadCertificateUseNotAllowed,
        ua.StatusCodes.BadSecurityChecksFailed,
        ua.StatusCodes.BadSecurityModeRejected,
        ua.StatusCodes.BadSecurityPolicyRejected,
        ua.StatusCodes.BadIdentityTokenRejected,
        ua.StatusCodes.BadIdentityTokenInvalid,
        ua.StatusCodes.BadUserAccessDenied,
    }
)


@dataclass(frozen=True, slots=True)
class PlcUser:
    """The user name and password of the PLC session; the password never shows in a repr."""

    username: str
    password: str = field(repr=False)


@dataclass(frozen=True, slots=True)
class OpcUaClientSecurity:
    """What a SignAndEncrypt PLC link needs: its store, the policy, TOFU (sim only), a user."""

    store: PlcCertificateStore
    policy: str = "auto"
    trust_on_first_use: bool = False
    user: PlcUser | None = None

    def __post_init__(self) -> None:
        if self.policy != "auto" and self.policy not in _POLICIES:
            raise ValueError(f"OPC UA policy {self.policy!r}: expected auto or {list(_POLICIES)}")


def read_user_file(path: Path) -> PlcUser:
    """The user of `[plc] opcua_user_file`: name on line 1, password on line 2, mode 0600."""
    try:
        text = read_private_text(path, "plc opcua_user_file")
    except CertificateError as err:
        raise PlcSecurityError(str(err)) from err
    lines = text.splitlines()
    if len(lines) < 2 or not lines[0].strip() or not lines[1]:
        raise PlcSecurityError(
            f"plc opcua_user_file {path}: expected the user name on the first line and the "
            "password on the second"
        )
    return PlcUser(lines[0].strip(), lines[1])


def _policies_wanted(policy: str) -> list[str]:
    return list(_POLICIES) if policy == "auto" else [policy]


def choose_endpoint(
    endpoints: list[ua.EndpointDescription], policy: str
) -> tuple[str, ua.EndpointDescription]:
    """The SignAndEncrypt endpoint of the best accepted policy; PlcSecurityError if none."""
    secure = [e for e in endpoints if e.SecurityMode == ua.MessageSecurityMode.SignAndEncrypt]
    for name in _policies_wanted(policy):
        for endpoint in secure:
            if endpoint.SecurityPolicyUri == _POLICIES[name].URI:
                return name, endpoint
    offered = sorted(
        {f"{e.SecurityPolicyUri.rsplit('#', 1)[-1]}/{e.SecurityMode.name}" for e in endpoints}
    )
    raise PlcSecurityError(
        f"the PLC offers no SignAndEncrypt endpoint with {' or '.join(_policies_wanted(policy))} "
        f"(it offers {', '.join(offered) or 'nothing'}); refusing an unsecured session"
    )


def check_plc_certificate(
    security: OpcUaClientSecurity, der: bytes, now: datetime.datetime
) -> None:
    """Accept the PLC's certificate only when trusted (or, in sim, trusted on first use)."""
    if not der:
        raise PlcSecurityError("the PLC's secure endpoint carries no certificate")
    try:
        info = describe(load_certificate_bytes(der), "trusted")
    except CertificateError as err:
        raise PlcSecurityError(f"the PLC's certificate is unreadable: {err}") from err
    store = security.store
    if not store.is_trusted(der):
        if store.state_of(info.thumbprint) != "rejected" and security.trust_on_first_use:
            store.record_seen(der, "trusted")
            _log.warning(
                "sim: trusted the PLC certificate %s (%s) on first use",
                info.thumbprint,
                info.subject,
                extra={"thumbprint": info.thumbprint},
            )
        else:
            store.record_seen(der, "rejected")
            raise PlcSecurityError(
                f"the PLC's certificate {info.thumbprint} ({info.subject}) is not trusted: "
                f"check it with the PLC's integrator, then `cell certs trust --plc "
                f"{info.thumbprint[:16]}` (filed under {store.rejected_dir})"
            )
    if not info.valid_at(now):
        raise PlcSecurityError(
            f"the PLC's certificate {info.thumbprint} is not valid now (valid "
            f"{info.not_before:%Y-%m-%d} to {info.not_after:%Y-%m-%d}): renew it on the PLC"
        )


async def secure_client(
    client: Client,
    security: OpcUaClientSecurity,
    endpoint_url: str,
    *,
    timeout_s: float,
    clock: Clock,
) -> str:
    """Make `client` open a SignAndEncrypt session with the pinned PLC certificate.

    Returns the policy chosen. PlcSecurityError when the PLC or its certificate will not do;
    network errors (timeouts, refused connections) propagate unchanged.
    """
    store = security.store
    try:
        own = store.client_certificate()
    except CertificateError as err:
        raise PlcSecurityError(str(err)) from err
    now = datetime.datetime.fromtimestamp(clock.wall_ns() / 1e9, datetime.UTC)
    if not own.valid_at(now):
        raise PlcSecurityError(
            f"the PLC client certificate {own.thumbprint} is not valid now: renew it with "
            "`cell certs init --plc-client --force` and make the PLC trust the new one"
        )
    discovery = Client(endpoint_url, timeout=timeout_s)
    endpoints: list[ua.EndpointDescription] = await discovery.connect_and_get_server_endpoints()
    name, endpoint = choose_endpoint(endpoints, security.policy)
    der = _first_certificate(bytes(endpoint.ServerCertificate or b""))
    check_plc_certificate(security, der, now)
    cert_der = store.client_cert_path.read_bytes()
    client.application_uri = application_uri_of(load_certificate_bytes(cert_der)) or (
        client.application_uri
    )
    client.name = client.description = "cell supervisor PLC link"
    try:
        await client.set_security(
            _POLICIES[name],
            # Paths, not bytes: asyncua tells PEM from DER by the file name.
            str(store.client_cert_path),
            str(store.client_key_path),
            server_certificate=der,
            mode=ua.MessageSecurityMode.SignAndEncrypt,
        )
    except (ValueError, TypeError, UaError) as err:
        raise PlcSecurityError(f"cannot use the PLC client certificate: {err}") from err
    if security.user is not None:
        client.set_user(security.user.username)
        client.set_password(security.user.password)
    return name


def _first_certificate(chain: bytes) -> bytes:
    """The leaf of a DER certificate chain (a server may send its chain concatenated)."""
    if len(chain) < 4 or chain[0] != 0x30 or chain[1] != 0x82:
        return chain  # not a long-form SEQUENCE: let the certificate check say what it is
    return chain[: int.from_bytes(chain[2:4], "big") + 4]


def describe_refusal(code: Any) -> str:
    """A session refusal by the PLC in words: what it means and what to do."""
    status = ua.StatusCode(int(code))
    return (
        f"the PLC refused the session ({status.name}): it must trust this supervisor's PLC "
        "client certificate (`cell certs list --plc` shows it) and accept its user, if one is set"
    )
