"""The OPC UA PLC link secured: SignAndEncrypt against the mock's secured endpoint on 127.0.0.1,
the PLC certificate pinned through the trust store, refusals said once, and the config rules."""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from asyncua import Client, ua
from asyncua.ua.uaerrors import UaStatusCodeError

from cell import CommandKind, CommandOutcome, ConfigError, SafetyReason, SystemClock, load_settings
from cell._certs import PlcCertificateStore
from gateways.plc import (
    CommandExecutor,
    OpcUaClientSecurity,
    OpcUaPlcLink,
    PlcPoller,
    PlcSecurityError,
    PlcUser,
    read_user_file,
)
from gateways.plc._registers import ROBOT_MODE
from tests.gateways.plc.conftest import Gateway, Ledger, MockPlcProcess, eventually, launch_mock_plc

pytestmark = pytest.mark.timeout(60)

RUNNING = 3  # ROBOT_MODE running


@dataclass
class SecuredPlc:
    """A mock PLC serving SignAndEncrypt only, and the supervisor-side store that trusts it."""

    plc: MockPlcProcess
    store: PlcCertificateStore
    pki: Path


def _user_file(path: Path, mode: int = 0o600) -> Path:
    path.write_text("plc-link\ns3cret pass\n")
    path.chmod(mode)
    return path


@pytest.fixture(scope="module")
def client_store(tmp_path_factory: pytest.TempPathFactory) -> PlcCertificateStore:
    """The supervisor's PLC client certificate, made once for the module (RSA keygen is slow)."""
    store = PlcCertificateStore(tmp_path_factory.mktemp("state"))
    store.create_client_certificate(application_uri="urn:test:cell-supervisor:plc-client")
    return store


@pytest.fixture
async def secured_plc(
    tmp_path: Path, client_store: PlcCertificateStore
) -> AsyncIterator[SecuredPlc]:
    """The mock with `--opcua-security sign_and_encrypt`, trusting our client certificate
    (written to its trust dir, as the launcher would) and requiring a user from a 0600 file."""
    store = PlcCertificateStore(tmp_path / "state")
    store.ensure_folders()
    for name in ("client_cert.der", "client_key.pem"):
        shutil.copy2(client_store.own_dir / name, store.own_dir / name)
    pki = tmp_path / "mock-pki"
    (pki / "trusted").mkdir(parents=True)
    shutil.copy2(client_store.client_cert_path, pki / "trusted" / "supervisor.der")
    users = _user_file(tmp_path / "mock-user")
    extra = ("--opcua-security", "sign_and_encrypt", "--opcua-pki", str(pki))
    extra += ("--opcua-user-file", str(users))
    async with launch_mock_plc(tmp_path / "mockplc.log", opcua_port=0, extra_args=extra) as plc:
        assert plc.opcua_certificate, "the secured mock names its certificate"
        yield SecuredPlc(plc, store, pki)


def _secured_link(
    plc: MockPlcProcess, store: PlcCertificateStore, *, user: PlcUser | None = None
) -> OpcUaPlcLink:
    security = OpcUaClientSecurity(store, user=user)
    return OpcUaPlcLink(
        plc.opcua_endpoint, clock=SystemClock(), allow_no_security=False, security=security
    )


async def test_a_secured_gateway_reads_status_and_runs_select_and_start(
    secured_plc: SecuredPlc, tmp_path: Path
) -> None:
    store = secured_plc.store
    store.trust(secured_plc.plc.opcua_certificate)  # `cell certs trust --plc FILE`
    user = read_user_file(_user_file(tmp_path / "user"))
    assert "s3cret" not in repr(user)
    clock = SystemClock()

    async def ignore(_value: object) -> None:
        pass

    async with (
        _secured_link(secured_plc.plc, store, user=user) as link,
        PlcPoller(link, clock, source=link.address, on_safety=ignore, on_status=ignore) as poller,
    ):
        assert link.is_up, link.statistics().last_cause
        assert link.security_policy == "Basic256Sha256"  # the only one the mock offers
        block = await link.read_status_block()
        assert len(block) == 40 and block[0] == 0x0100
        ledger = Ledger()
        executor = CommandExecutor(link, clock, poller.view, ledger)
        gateway = Gateway(link, poller, executor, ledger, clock)  # type: ignore[arg-type]
        await gateway.until_safety(lambda s: s.ok, timeout_s=3.0, what="ok over SignAndEncrypt")
        await eventually(lambda: poller.status.cmd_enabled, timeout_s=2.0, what="ready")
        selected = await executor.execute(CommandKind.SELECT_PROGRAM, gateway.frame(), program=2)
        assert selected.outcome is CommandOutcome.ACCEPTED, selected.detail
        started = await executor.execute(CommandKind.START, gateway.frame())
        assert started.outcome is CommandOutcome.ACCEPTED, started.detail
        assert (await link.read_back(ROBOT_MODE.address, 1)) == (RUNNING,)


async def test_an_untrusted_plc_certificate_is_refused_and_said_once(
    secured_plc: SecuredPlc, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="gateways.plc")
    store = secured_plc.store  # trusts no PLC certificate
    clock = SystemClock()
    snapshots: list[object] = []

    async def on_safety(snapshot: object) -> None:
        snapshots.append(snapshot)

    async def ignore(_value: object) -> None:
        pass

    link = OpcUaPlcLink(
        secured_plc.plc.opcua_endpoint,
        clock=clock,
        allow_no_security=False,
        security=OpcUaClientSecurity(store),
        reconnect_delay_s=0.05,
        reconnect_delay_max_s=0.1,
    )
    async with (
        link,
        PlcPoller(
            link, clock, source=link.address, on_safety=on_safety, on_status=ignore
        ) as poller,
    ):
        assert not link.is_up
        failures = link.statistics().failures
        await eventually(
            lambda: link.statistics().failures >= failures + 3, timeout_s=5.0, what="retries"
        )
        snapshot = await eventually(
            lambda: poller.safety if SafetyReason.LINK_DOWN in poller.safety.reasons else None,
            timeout_s=2.0,
            what="link_down",
        )
        assert not snapshot.ok
        assert "not trusted" in link.statistics().last_cause
    refusals = [r for r in caplog.records if getattr(r, "security_refusal", False)]
    assert len(refusals) == 1, [r.getMessage() for r in refusals]
    message = refusals[0].getMessage()
    assert "is not trusted" in message and "cell certs trust --plc" in message
    # Filed for an administrator to look at and trust by its thumbprint.
    assert [i.state for i in store.listing()] == ["rejected"]
    assert not any(" down: " in r.getMessage() for r in caplog.records)


async def test_the_mock_refuses_a_client_it_does_not_trust_and_a_nosecurity_session(
    secured_plc: SecuredPlc, tmp_path: Path
) -> None:
    # A supervisor whose client certificate the PLC has never seen.
    stranger = PlcCertificateStore(tmp_path / "stranger")
    stranger.create_client_certificate(application_uri="urn:test:stranger")
    stranger.trust(secured_plc.plc.opcua_certificate)
    user = read_user_file(_user_file(tmp_path / "user"))
    async with _secured_link(secured_plc.plc, stranger, user=user) as link:
        assert not link.is_up
        assert "the PLC refused the session" in link.statistics().last_cause
    # asyncua's own client with no security but the right user: asyncua would let it make a
    # session on the discovery channel; the mock refuses it.
    client = Client(secured_plc.plc.opcua_endpoint, timeout=2)
    with pytest.raises(ua.UaError, match="No matching endpoints"):
        await client.connect()  # a well-behaved client refuses by itself
    await client.connect_sessionless()  # a rogue one goes on over the NoSecurity channel
    try:
        created = await client.uaclient.create_session(
            ua.CreateSessionParameters(
                ClientNonce=os.urandom(32),
                ClientDescription=ua.ApplicationDescription(ApplicationUri="urn:rogue"),
                EndpointUrl=secured_plc.plc.opcua_endpoint,
                SessionName="rogue",
                RequestedSessionTimeout=10_000,
            )
        )
        token = ua.UserNameIdentityToken(
            PolicyId=created.ServerEndpoints[0].UserIdentityTokens[0].PolicyId,
            UserName=user.username,
            Password=user.password.encode(),
        )
        with pytest.raises(UaStatusCodeError) as refused:
            await client.uaclient.activate_session(
                ua.ActivateSessionParameters(UserIdentityToken=token)
            )
        assert ua.StatusCode(refused.value.code).name == "BadUserAccessDenied"
    finally:
        client.disconnect_socket()


async def test_nosecurity_plc_is_refused_when_security_is_required(
    tmp_path: Path, client_store: PlcCertificateStore
) -> None:
    async with launch_mock_plc(tmp_path / "mockplc.log", opcua_port=0) as plc:
        link = _secured_link(plc, client_store)
        async with link:
            assert not link.is_up
            cause = link.statistics().last_cause
            assert "offers no SignAndEncrypt endpoint" in cause, cause
            assert "refusing an unsecured session" in cause
    with pytest.raises(ValueError, match="SignAndEncrypt"):
        OpcUaPlcLink(plc.opcua_endpoint, clock=SystemClock(), allow_no_security=False)


def test_config_requires_security_and_a_trusted_plc_outside_sim(
    tmp_path: Path, client_store: PlcCertificateStore
) -> None:
    state = tmp_path / "state"
    base = {"sim": False, "plc_protocol": "opcua", "state_dir": str(state)}
    with pytest.raises(ConfigError, match='opcua_security = "sign_and_encrypt"'):
        load_settings(None, base)
    secured = {**base, "plc_opcua_security": "sign_and_encrypt"}
    with pytest.raises(ConfigError, match="cell certs init --plc-client"):
        load_settings(None, secured)
    store = PlcCertificateStore(state)
    store.ensure_folders()
    for name in ("client_cert.der", "client_key.pem"):
        shutil.copy2(client_store.own_dir / name, store.own_dir / name)
    with pytest.raises(ConfigError, match="no trusted PLC certificate"):
        load_settings(None, secured)
    # Any certificate file will do for the check; the link pins the exact bytes.
    store.trust(str(client_store.client_cert_path))
    settings = load_settings(None, secured)
    assert settings.plc_opcua_security == "sign_and_encrypt"
    assert settings.plc_opcua_policy == "auto"
    # In --sim NoSecurity on loopback stays the default.
    assert load_settings(None, {"sim": True, "plc_protocol": "opcua"}).plc_opcua_security == "none"


def test_the_user_file_must_be_0600_and_is_never_in_the_settings(
    tmp_path: Path,
) -> None:
    loose = _user_file(tmp_path / "loose", 0o644)
    secured = {"sim": True, "plc_protocol": "opcua", "plc_opcua_security": "sign_and_encrypt"}
    with pytest.raises(ConfigError, match=r"mode 0644.*chmod 600"):
        load_settings(None, {**secured, "plc_opcua_user_file": str(loose)})
    with pytest.raises(PlcSecurityError, match="chmod 600"):
        read_user_file(loose)
    os.chmod(loose, 0o600)
    settings = load_settings(None, {**secured, "plc_opcua_user_file": str(loose)})
    assert "s3cret" not in settings.to_json()
    with pytest.raises(ConfigError, match="encrypted"):
        load_settings(None, {"sim": True, "plc_opcua_user_file": str(loose)})
