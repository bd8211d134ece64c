"""The MES OPC UA server's security, against a real asyncua server on 127.0.0.1.

A small stand-alone server (one object, a job method `Start`, a method that is no job method,
a variable) is secured by `configure_security` exactly as the MES gateway's is; real asyncua
clients connect to it with real certificates. Users are checked by a real identity service
(`cell.approval`'s IdentityService with its SQLite store), held in this process.
"""

from __future__ import annotations

import asyncio
import shutil
import sys
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import pytest_asyncio
from argon2 import PasswordHasher
from asyncua import Client, Server, ua
from asyncua.crypto import security_policies
from asyncua.ua.uaerrors import UaStatusCodeError
from cryptography.x509.oid import ExtendedKeyUsageOID

from cell import FakeClock, LoginResult, Role, Session, Settings, SystemClock, load_settings
from cell._certs import CertificateStore, create_application_certificate, thumbprint_of
from cell._types import AuditEntryDraft
from cell.approval import IdentityService, IdentityStore, LoginLimits
from gateways.mes._security import configure_security
from gateways.mes._truststore import ledger_trust_changes
from gateways.mes._users import LOGIN_TIMEOUT_S, MesUser, current_user
from tests.conftest import free_port

pytestmark = [pytest.mark.asyncio(loop_scope="module"), pytest.mark.timeout(120)]

ROOT = Path(__file__).resolve().parents[3]
BASIC = security_policies.SecurityPolicyBasic256Sha256
PSS = security_policies.SecurityPolicyAes256Sha256RsaPss
USERS = {
    "mes": ("mes-password", frozenset({Role.MES})),
    "viewer": ("viewer-password", frozenset({Role.VIEWER})),
    "op1": ("op1-password", frozenset({Role.OPERATOR})),
    "boss": ("boss-password", frozenset({Role.ADMIN})),
}


@dataclass
class ClientCert:
    """A client application (or user) certificate and its key, made for one test."""

    cert: Path
    key: Path
    uri: str

    @property
    def der(self) -> bytes:
        return self.cert.read_bytes()


async def make_cert(folder: Path, name: str) -> ClientCert:
    """A self-signed client certificate made with asyncua's helper (cryptography inside)."""
    await asyncio.to_thread(folder.mkdir, parents=True, exist_ok=True)
    uri = f"urn:test:{name}"
    cert, key = folder / f"{name}.der", folder / f"{name}.pem"
    # The project's own maker: it dates the certificate from a few minutes back, so the
    # servers' fake clocks (set when the fixture started) already find it valid.
    await asyncio.to_thread(
        create_application_certificate,
        cert,
        key,
        common_name=name,
        application_uri=uri,
        usages=(ExtendedKeyUsageOID.CLIENT_AUTH,),
    )
    return ClientCert(cert, key, uri)


class Identity:
    """The real identity service, with a switch that makes it stop answering."""

    def __init__(self, service: IdentityService) -> None:
        self.service = service
        self.hang = False
        self.logins: list[tuple[str, str]] = []
        self.sources: list[str] = []

    async def login(
        self, username: str, password: str, terminal: str, source: str = ""
    ) -> LoginResult:
        self.logins.append((username, terminal))
        self.sources.append(source)
        if self.hang:
            await asyncio.Event().wait()
        return await self.service.login(username, password, terminal, source)

    async def logout(self, token: str) -> None:
        await self.service.logout(token)

    async def check(self, token: str, touch: bool = True) -> Session | None:
        return await self.service.check(token, touch)

    async def open_certificate_session(
        self, name: str, role: Role, thumbprint: str, terminal: str
    ) -> LoginResult:
        return await self.service.open_certificate_session(name, role, thumbprint, terminal)


@dataclass
class SecuredServer:
    """One secured server and what its callbacks saw."""

    server: Server
    url: str
    settings: Settings
    store: CertificateStore
    clock: FakeClock | SystemClock
    callers: list[MesUser | None] = field(default_factory=list)


@dataclass
class World:
    """Everything the tests share: two servers (plant and sim), identity, ledger, certs."""

    plant: SecuredServer
    sim: SecuredServer
    identity: Identity
    ledger: list[AuditEntryDraft]
    trusted_client: ClientCert
    certs: Path

    def actions(self) -> list[str]:
        return [entry.action for entry in self.ledger]


async def build_server(
    settings: Settings, identity: Identity, ledger: list[AuditEntryDraft], clock: Any
) -> SecuredServer:
    server = Server()
    await server.init()
    url = f"opc.tcp://127.0.0.1:{settings.opcua_port}/"
    server.set_endpoint(url)
    idx = await server.register_namespace("urn:test:jobs")
    jobs = await server.nodes.objects.add_object(idx, "Jobs")
    state = await jobs.add_variable(idx, "State", 1)
    await state.set_writable()
    built = SecuredServer(server, url, settings, CertificateStore(settings.state_path), clock)

    async def start(parent: ua.NodeId) -> list[ua.Variant]:
        built.callers.append(current_user())
        return [ua.Variant(True, ua.VariantType.Boolean)]

    async def describe(parent: ua.NodeId) -> list[ua.Variant]:
        return [ua.Variant("not a job method", ua.VariantType.String)]

    await jobs.add_method(idx, "Start", start, [], [ua.VariantType.Boolean])
    await jobs.add_method(idx, "Describe", describe, [], [ua.VariantType.String])

    async def record(draft: AuditEntryDraft) -> int:
        ledger.append(draft)
        return len(ledger)

    await configure_security(server, settings, identity, record=record, clock=clock)
    await server.start()
    return built


@pytest_asyncio.fixture(loop_scope="module", scope="module")
async def world(tmp_path_factory: pytest.TempPathFactory) -> AsyncIterator[World]:
    base = tmp_path_factory.mktemp("mes-security")
    certs = base / "certs"
    user_cert = await make_cert(certs, "line1-user")
    trusted_client = await make_cert(certs, "mes-client")

    ledger: list[AuditEntryDraft] = []
    hasher = PasswordHasher(time_cost=1, memory_cost=8 * 1024, parallelism=1)
    store = IdentityStore(base / "identity.sqlite3", hasher, time.time_ns, actor="test")
    for name, (password, roles) in USERS.items():
        store.add_user(name, password, roles)

    async def identity_record(draft: AuditEntryDraft) -> int:
        ledger.append(draft)
        return len(ledger)

    # One client certificate logs in right after another test's wrong password: without the
    # short delay after a failure (tests/cell/approval covers it).
    limits = LoginLimits(first_delay_s=0.0)
    service = IdentityService(store, SystemClock(), identity_record, limits=limits)
    service.prepare_users(sim=False)
    identity = Identity(service)

    # The plant server: a config file with a certificate user, `cell certs init` beforehand.
    plant_state = base / "plant"
    config = base / "cell.toml"
    config.write_text(
        "[mes.certificate_users]\n"
        f'"{thumbprint_of(user_cert.der)}" = {{ name = "line1-mes", role = "mes" }}\n'
    )
    plant_settings = load_settings(
        config, {"state_dir": str(plant_state), "opcua_port": free_port(), "sim": False}
    )
    code, _, err = await cell_cli("certs", "init", "--state-dir", str(plant_state))
    assert code == 0, err
    plant_store = CertificateStore(plant_state)
    plant_store.trust(str(trusted_client.cert))
    await ledger_trust_changes(plant_store, identity_record)  # start the tests with none pending
    ledger.clear()
    clock = FakeClock(wall_ns=time.time_ns(), monotonic_ns=time.monotonic_ns())
    plant = await build_server(plant_settings, identity, ledger, clock)

    sim_settings = Settings(sim=True, state_dir=str(base / "sim"), opcua_port=free_port())
    sim = await build_server(sim_settings, identity, ledger, SystemClock())
    try:
        yield World(plant, sim, identity, ledger, trusted_client, certs)
    finally:
        await plant.server.stop()
        await sim.server.stop()
        store.close()


async def connect(
    url: str,
    cert: ClientCert | None,
    *,
    policy: Any = BASIC,
    user: str = "",
    password: str = "",
    user_cert: ClientCert | None = None,
) -> Client:
    client = Client(url, timeout=5)
    if cert is not None:
        client.application_uri = cert.uri
        await client.set_security(policy, str(cert.cert), str(cert.key))
    if user:
        client.set_user(user)
        client.set_password(password)
    if user_cert is not None:
        await client.load_client_certificate(str(user_cert.cert))
        await client.load_private_key(str(user_cert.key))
    await client.connect()
    return client


async def jobs_of(client: Client) -> tuple[Any, int]:
    """The test object, and its namespace index as this server numbers it."""
    idx = await client.get_namespace_index("urn:test:jobs")
    return await client.nodes.objects.get_child(f"{idx}:Jobs"), idx


async def call_start(client: Client) -> Any:
    jobs, idx = await jobs_of(client)
    return await jobs.call_method(f"{idx}:Start")


async def cell_cli(*args: str) -> tuple[int, str, str]:
    """Run `python -m cell ARGS` without blocking the servers on this event loop."""
    process = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "cell",
        *args,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        cwd=ROOT,
    )
    out, err = await asyncio.wait_for(process.communicate(), timeout=60)
    return int(process.returncode or 0), out.decode(), err.decode()


def status_of(err: BaseException) -> str:
    """The OPC UA status name an asyncua error carries."""
    if isinstance(err, UaStatusCodeError):
        return ua.StatusCode(err.code).name
    return type(err).__name__ + ": " + str(err)


# ----------------------------------------------------------------------------- passwords


@pytest.mark.parametrize("policy", [BASIC, PSS], ids=["Basic256Sha256", "Aes256_Sha256_RsaPss"])
async def test_the_mes_user_calls_a_job_method_over_sign_and_encrypt(
    world: World, policy: Any
) -> None:
    plant = world.plant
    client = await connect(
        plant.url, world.trusted_client, policy=policy, user="mes", password="mes-password"
    )
    try:
        assert client.security_policy.Mode == ua.MessageSecurityMode.SignAndEncrypt
        assert await call_start(client) is True
    finally:
        await client.disconnect()
    assert plant.callers[-1] == MesUser("mes", frozenset({Role.MES}), "password", "opcua:127.0.0.1")
    assert ("mes", "opcua:127.0.0.1") in world.identity.logins
    # Failed logins are counted per source: this client's certificate at its address.
    thumbprint = thumbprint_of(world.trusted_client.der)
    assert world.identity.sources[-1] == f"opcua:{thumbprint[:16]}@127.0.0.1"
    assert "identity.login" in world.actions()
    assert "opcua.session_activated" in world.actions()


async def test_a_wrong_password_is_refused(world: World) -> None:
    with pytest.raises(Exception) as caught:
        await connect(world.plant.url, world.trusted_client, user="mes", password="guess-again")
    assert status_of(caught.value) == "BadUserAccessDenied"
    assert world.ledger[-1].action == "opcua.login_refused"


async def test_a_viewer_reads_but_may_not_call_or_write(world: World) -> None:
    client = await connect(
        world.plant.url, world.trusted_client, user="viewer", password="viewer-password"
    )
    try:
        jobs, idx = await jobs_of(client)
        state = await jobs.get_child(f"{idx}:State")
        assert await state.read_value() == 1
        with pytest.raises(UaStatusCodeError) as refused:
            await jobs.call_method(f"{idx}:Start")
        assert status_of(refused.value) == "BadUserAccessDenied"
        with pytest.raises(UaStatusCodeError) as no_write:
            await state.write_value(ua.Variant(2, ua.VariantType.Int64))
        assert status_of(no_write.value) == "BadUserAccessDenied"
        assert await state.read_value() == 1
    finally:
        await client.disconnect()


async def test_even_the_mes_user_may_call_only_the_job_methods_and_not_write(
    world: World,
) -> None:
    client = await connect(
        world.plant.url, world.trusted_client, user="mes", password="mes-password"
    )
    try:
        jobs, idx = await jobs_of(client)
        with pytest.raises(UaStatusCodeError) as refused:
            await jobs.call_method(f"{idx}:Describe")
        assert status_of(refused.value) == "BadUserAccessDenied"
        state = await jobs.get_child(f"{idx}:State")
        with pytest.raises(UaStatusCodeError) as no_write:
            await state.write_value(ua.Variant(3, ua.VariantType.Int64))
        assert status_of(no_write.value) == "BadUserAccessDenied"
    finally:
        await client.disconnect()


async def test_an_admin_may_call_job_methods_but_an_operator_may_not_log_in(world: World) -> None:
    client = await connect(
        world.plant.url, world.trusted_client, user="boss", password="boss-password"
    )
    try:
        assert await call_start(client) is True
    finally:
        await client.disconnect()
    assert world.plant.callers[-1] is not None
    assert world.plant.callers[-1].roles == frozenset({Role.ADMIN})
    with pytest.raises(Exception) as caught:
        await connect(world.plant.url, world.trusted_client, user="op1", password="op1-password")
    assert status_of(caught.value) == "BadUserAccessDenied"
    refused = world.ledger[-1]
    assert refused.action == "opcua.login_refused"
    assert "no OPC UA role" in str(refused.parameters["reason"])


async def test_the_session_timeout_the_server_announces_is_60_s(world: World) -> None:
    client = await connect(
        world.plant.url, world.trusted_client, user="mes", password="mes-password"
    )
    try:
        # The asyncua client asks for an hour; the server revises it.
        assert client.session_timeout == 60_000
    finally:
        await client.disconnect()


async def test_an_identity_service_that_does_not_answer_refuses_the_login_in_time(
    world: World,
) -> None:
    world.identity.hang = True
    clock = world.plant.clock
    assert isinstance(clock, FakeClock)
    asked = len(world.identity.logins)
    try:
        attempt = asyncio.ensure_future(
            connect(world.plant.url, world.trusted_client, user="mes", password="mes-password")
        )
        for _ in range(500):  # until the server waits on the identity service (bounded)
            await asyncio.sleep(0.01)
            if len(world.identity.logins) > asked:
                break
        assert len(world.identity.logins) > asked, "the login never reached the identity service"
        await clock.advance(LOGIN_TIMEOUT_S + 0.1)
        with pytest.raises(Exception) as caught:
            await attempt
    finally:
        world.identity.hang = False
    assert status_of(caught.value) == "BadUserAccessDenied"
    assert world.ledger[-1].parameters["reason"] == "the identity service did not answer in time"


async def test_each_call_sees_its_own_caller_and_nobody_outside_a_call(world: World) -> None:
    plant = world.plant
    mes = await connect(plant.url, world.trusted_client, user="mes", password="mes-password")
    boss = await connect(plant.url, world.trusted_client, user="boss", password="boss-password")
    try:
        plant.callers.clear()
        await asyncio.gather(*(call_start(c) for c in (mes, boss, mes, boss, mes)))
    finally:
        await mes.disconnect()
        await boss.disconnect()
    assert sorted(u.name for u in plant.callers if u is not None) == [
        "boss",
        "boss",
        "mes",
        "mes",
        "mes",
    ]
    assert current_user() is None


async def test_a_session_does_not_move_to_a_channel_with_another_certificate(
    world: World,
) -> None:
    plant = world.plant
    owner = await connect(plant.url, world.trusted_client, user="mes", password="mes-password")
    thief_cert = await make_cert(world.certs, "thief")
    thief = Client(plant.url, timeout=5)
    thief.application_uri = thief_cert.uri
    await thief.set_security(BASIC, str(thief_cert.cert), str(thief_cert.key))
    try:
        await thief.connect_socket()
        await thief.send_hello()
        await thief.open_secure_channel()  # asyncua opens a channel for any certificate
        thief.uaclient.session.restore_authentication_token(
            owner.uaclient.session.authentication_token
        )
        thief._server_nonce = owner._server_nonce
        with pytest.raises(UaStatusCodeError) as refused:
            await thief.activate_session("mes", "mes-password")
        assert status_of(refused.value) == "BadSecurityChecksFailed"
        assert await call_start(owner) is True  # the owner's session is untouched
    finally:
        thief.disconnect_socket()
        await owner.disconnect()


# ----------------------------------------------------------------------------- endpoints


async def test_outside_sim_there_is_no_nosecurity_and_no_anonymous(world: World) -> None:
    client = Client(world.plant.url, timeout=5)
    endpoints = await client.connect_and_get_server_endpoints()
    offered = sorted(
        (e.SecurityPolicyUri.rsplit("#", 1)[-1], e.SecurityMode.name) for e in endpoints
    )
    assert offered == [
        ("Aes256_Sha256_RsaPss", "SignAndEncrypt"),
        ("Basic256Sha256", "SignAndEncrypt"),
    ]
    tokens = {t.TokenType for e in endpoints for t in e.UserIdentityTokens}
    assert ua.UserTokenType.Anonymous not in tokens
    # asyncua opens a NoSecurity channel for anyone (discovery needs one); the session on it
    # is refused by the server, not only by a well-behaved client's own endpoint check.
    with pytest.raises(UaStatusCodeError) as no_security:
        await connect(world.plant.url, None)
    assert status_of(no_security.value) == "BadSecurityModeRejected"
    with pytest.raises(Exception) as anonymous:
        await connect(world.plant.url, world.trusted_client)
    assert status_of(anonymous.value) == "BadIdentityTokenRejected"


async def test_in_sim_a_password_over_nosecurity_is_refused_and_anonymous_only_reads(
    world: World,
) -> None:
    sim = world.sim
    before = len(world.identity.logins)
    with pytest.raises(Exception) as caught:
        await connect(sim.url, None, user="mes", password="mes-password")
    assert status_of(caught.value) == "BadUserAccessDenied"
    assert len(world.identity.logins) == before, "the password reached the identity service"
    client = await connect(sim.url, None)
    try:
        jobs, idx = await jobs_of(client)
        assert await (await jobs.get_child(f"{idx}:State")).read_value() == 1
        with pytest.raises(UaStatusCodeError) as refused:
            await jobs.call_method(f"{idx}:Start")
        assert status_of(refused.value) == "BadUserAccessDenied"
    finally:
        await client.disconnect()
    endpoints = await Client(sim.url, timeout=5).connect_and_get_server_endpoints()
    for endpoint in endpoints:
        if endpoint.SecurityMode == ua.MessageSecurityMode.None_:
            assert [t.TokenType for t in endpoint.UserIdentityTokens] == [
                ua.UserTokenType.Anonymous
            ]


# ----------------------------------------------------------------------------- trust store


async def test_an_unknown_client_certificate_is_rejected_until_trusted(world: World) -> None:
    plant = world.plant
    stranger = await make_cert(world.certs, "stranger")
    thumbprint = thumbprint_of(stranger.der)
    with pytest.raises(Exception) as caught:
        await connect(plant.url, stranger, user="mes", password="mes-password")
    assert status_of(caught.value) == "BadCertificateUntrusted"
    assert plant.store.state_of(thumbprint) == "rejected"
    assert world.ledger[-1].action == "opcua.cert_rejected_unknown"
    assert world.ledger[-1].parameters["thumbprint"] == thumbprint

    code, _, err = await cell_cli(
        "certs", "trust", thumbprint[:12], "--state-dir", plant.settings.state_dir
    )
    assert code == 0, err
    client = await connect(plant.url, stranger, user="mes", password="mes-password")
    try:
        assert await call_start(client) is True
    finally:
        await client.disconnect()
    # The command line's change reaches the ledger through the gateway.
    assert await ledger_trust_changes(plant.store, _append_to(world.ledger)) == 1
    entry = world.ledger[-1]
    assert entry.action == "opcua.cert_trusted"
    assert entry.parameters["thumbprint"] == thumbprint


async def test_in_sim_an_unknown_client_certificate_is_trusted_on_first_use(world: World) -> None:
    sim = world.sim
    newcomer = await make_cert(world.certs, "newcomer")
    client = await connect(sim.url, newcomer, user="mes", password="mes-password")
    try:
        assert await call_start(client) is True
    finally:
        await client.disconnect()
    assert sim.store.state_of(thumbprint_of(newcomer.der)) == "trusted"
    assert "opcua.cert_trusted_on_first_use" in world.actions()
    code, out, err = await cell_cli("certs", "list", "--state-dir", sim.settings.state_dir)
    assert code == 0, err
    rows = [line.split()[:2] for line in out.splitlines()]
    assert ["trusted", thumbprint_of(newcomer.der)] in rows


async def test_a_rejected_certificate_stays_rejected_in_sim(world: World) -> None:
    sim = world.sim
    outcast = await make_cert(world.certs, "outcast")
    shutil.copy(outcast.cert, sim.store.rejected_dir / f"{thumbprint_of(outcast.der)}.der")
    with pytest.raises(Exception) as caught:
        await connect(sim.url, outcast, user="mes", password="mes-password")
    assert status_of(caught.value) == "BadCertificateUntrusted"


# ----------------------------------------------------------------------------- certificate users


async def test_a_certificate_user_logs_in_with_its_configured_role(world: World) -> None:
    plant = world.plant
    user_cert_path = world.certs / "line1-user.der"
    user_cert = ClientCert(user_cert_path, world.certs / "line1-user.pem", "urn:test:line1-user")
    client = await connect(plant.url, world.trusted_client, user_cert=user_cert)
    try:
        assert await call_start(client) is True
        # The identity service opened a session for it on the gateway's word, from which the
        # jobs service resolves the person: the configured name, with the configured role.
        caller = plant.callers[-1]
        assert caller is not None and caller.identity_token
        session = await world.identity.check(caller.identity_token)
        assert session is not None
        assert (session.username, session.roles) == ("line1-mes", frozenset({Role.MES}))
    finally:
        await client.disconnect()
    assert plant.callers[-1] == MesUser(
        "line1-mes", frozenset({Role.MES}), "certificate", "opcua:127.0.0.1"
    )
    activated = [e for e in world.ledger if e.action == "opcua.session_activated"][-1]
    assert activated.person == "line1-mes"
    assert activated.parameters["via"] == "certificate"
    opened = [e for e in world.ledger if e.action == "identity.certificate_session"][-1]
    assert opened.person == "line1-mes" and opened.parameters["role"] == "mes"
    # Closing the OPC UA session ends the identity session with it.
    for _ in range(100):
        if await world.identity.check(caller.identity_token) is None:
            break
        await asyncio.sleep(0.02)
    assert await world.identity.check(caller.identity_token) is None


async def test_a_certificate_not_in_the_table_is_no_user(world: World) -> None:
    nobody = await make_cert(world.certs, "nobody")
    with pytest.raises(Exception) as caught:
        await connect(world.plant.url, world.trusted_client, user_cert=nobody)
    assert status_of(caught.value) == "BadUserAccessDenied"


def _append_to(ledger: list[AuditEntryDraft]) -> Any:
    async def record(draft: AuditEntryDraft) -> int:
        ledger.append(draft)
        return len(ledger)

    return record


# ----------------------------------------------------------------------------- alarm actions


async def test_an_admins_identity_session_lives_as_long_as_the_opcua_session(
    world: World,
) -> None:
    # Kept for the alarm service to verify an Acknowledge; closed when the OPC UA session is.
    client = await connect(
        world.plant.url, world.trusted_client, user="boss", password="boss-password"
    )
    try:
        assert await call_start(client) is True
        admin = world.plant.callers[-1]
        assert admin is not None and admin.identity_token
        assert admin.identity_token not in repr(admin)
        session = await world.identity.service.check(admin.identity_token, touch=False)
        assert session is not None and session.username == "boss"
    finally:
        await client.disconnect()
    deadline = time.monotonic() + 5
    while await world.identity.service.check(admin.identity_token, touch=False) is not None:
        assert time.monotonic() < deadline, "the identity session outlived the OPC UA session"
        await asyncio.sleep(0.05)
    # An MES account's is kept too: the jobs service resolves the person from it.
    client = await connect(
        world.plant.url, world.trusted_client, user="mes", password="mes-password"
    )
    try:
        assert await call_start(client) is True
        mes = world.plant.callers[-1]
        assert mes is not None and mes.identity_token
        session = await world.identity.service.check(mes.identity_token, touch=False)
        assert session is not None and session.username == "mes"
    finally:
        await client.disconnect()
    # A viewer's is not: it may neither change jobs nor act on alarms.
    seen = len(world.ledger)
    client = await connect(
        world.plant.url, world.trusted_client, user="viewer", password="viewer-password"
    )
    await client.disconnect()
    ends = [(e.action, e.person) for e in world.ledger[seen:] if e.action.startswith("identity.")]
    assert ends == [("identity.login", "viewer"), ("identity.logout", "viewer")]
