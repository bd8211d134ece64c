"""Clients that die holding subscriptions: the MES server keeps their sessions only until the
session timeout, and its memory stays flat over round after round of SIGKILLed clients.

Each client is its own process: it connects (as the sim viewer), subscribes to data changes and
events, says so, and is killed with SIGKILL, so it never closes its session. The server's own
standard counters (Server/ServerDiagnostics/ServerDiagnosticsSummary) show the abandoned
sessions and subscriptions, then their removal once `[opcua] session_timeout_s` (5 s here, 60 s
by default) has passed; the gateway's resident memory is read from /proc.
"""

from __future__ import annotations

import asyncio
import itertools
import os
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from asyncua import Client, ua
from asyncua.crypto.cert_gen import setup_self_signed_certificate
from cryptography.x509.oid import ExtendedKeyUsageOID

from cell import Settings
from tests.conftest import ROOT, RunningCell, make_sim_settings, start_cell

pytestmark = pytest.mark.timeout(240)

ROUNDS = 3
CLIENTS_PER_ROUND = 10  # 30 killed clients in all
SESSION_TIMEOUT_S = 5
# What one round may add to the gateway's memory once its sessions are gone (a leak of the
# queued notifications of ten subscriptions would be far more).
GROWTH_PER_ROUND_KIB = 3 * 1024
KILLED_URI = "urn:cell-supervisor:tests:killed-client"

SESSIONS = ua.NodeId(
    ua.ObjectIds.Server_ServerDiagnostics_ServerDiagnosticsSummary_CurrentSessionCount
)
SUBSCRIPTIONS = ua.NodeId(
    ua.ObjectIds.Server_ServerDiagnostics_ServerDiagnosticsSummary_CurrentSubscriptionCount
)

# The client that gets killed: the sim viewer over Basic256Sha256 with a certificate of its own
# (anonymous sessions hold 2 subscriptions in all), a subscription with data changes on the
# server's clock (one a second, queued while nobody publishes) and events.
CLIENT = """
import asyncio, sys
from asyncua import Client, ua
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256

async def main(url, cert, key, uri):
    client = Client(url, timeout=4)
    client.application_uri = uri
    await client.set_security(
        SecurityPolicyBasic256Sha256, cert, key, mode=ua.MessageSecurityMode.SignAndEncrypt
    )
    client.set_user("viewer")
    client.set_password("viewer-sim")
    await client.connect()
    subscription = await client.create_subscription(100, None)
    await subscription.subscribe_data_change(
        [client.get_node(ua.NodeId(ua.ObjectIds.Server_ServerStatus_CurrentTime))]
    )
    await subscription.subscribe_events(client.nodes.server)
    print("subscribed", flush=True)
    await asyncio.sleep(3600)

asyncio.run(main(*sys.argv[1:5]))
"""


@pytest.fixture
def cell(tmp_path: Path) -> Iterator[RunningCell]:
    """A sim cell whose MES server drops an abandoned session after 5 s."""
    config = tmp_path / "cell.toml"
    config.write_text(f"[opcua]\nsession_timeout_s = {SESSION_TIMEOUT_S}\n")
    settings: Settings = make_sim_settings(tmp_path / "state")
    with start_cell(settings, tmp_path / "cell-run.log", ["--config", str(config)]) as running:
        yield running


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS for pid {pid}")


def _mes_pid(cell: RunningCell) -> int:
    services = cell.run_info()["services"]
    assert isinstance(services, dict)
    return int(services["gateways.mes"]["pid"])


async def _counts(observer: Client) -> tuple[int, int]:
    """(sessions, subscriptions) as the server reports them, the observer's session included."""
    sessions = await observer.get_node(SESSIONS).read_value()
    subscriptions = await observer.get_node(SUBSCRIPTIONS).read_value()
    return int(sessions), int(subscriptions)


async def _wait(url: str, ok: Callable[[int, int], bool], timeout_s: float) -> None:
    """Poll the counts with an observer of its own (anonymous, no subscription), so no session
    of the test's sits idle while the killed clients start (a 5 s session timeout is short on a
    loaded machine)."""
    seen = (-1, -1)
    try:
        async with asyncio.timeout(timeout_s), Client(url, timeout=4) as observer:
            while not ok(*seen):
                await asyncio.sleep(0.25)
                seen = await _counts(observer)
    except TimeoutError:
        raise AssertionError(f"sessions, subscriptions stayed {seen}") from None


def _kill_round(url: str, count: int, certificate: tuple[Path, Path]) -> None:
    cert, key = certificate
    clients = [
        subprocess.Popen(
            [sys.executable, "-c", CLIENT, url, str(cert), str(key), KILLED_URI],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
        )
        for _ in range(count)
    ]
    try:
        for client in clients:
            assert client.stdout is not None
            line = client.stdout.readline()
            assert line.strip() == "subscribed", client.stderr.read() if client.stderr else ""
    finally:
        for client in clients:
            os.kill(client.pid, signal.SIGKILL)
            client.wait(timeout=10)


async def test_killed_clients_are_dropped_after_the_session_timeout_and_memory_stays_flat(
    cell: RunningCell, tmp_path: Path
) -> None:
    url = f"opc.tcp://127.0.0.1:{cell.settings.opcua_port}/"
    pid = _mes_pid(cell)
    certificate = (tmp_path / "killed.der", tmp_path / "killed.pem")
    await setup_self_signed_certificate(
        certificate[1],
        certificate[0],
        KILLED_URI,
        "127.0.0.1",
        [ExtendedKeyUsageOID.CLIENT_AUTH],
        {"commonName": "killed clients"},
    )
    after_round: list[int] = []
    # Only the observer's own session, once the diagnostics have seen it.
    await _wait(url, lambda sessions, subs: (sessions, subs) == (1, 0), 10)
    for _ in range(ROUNDS):
        await asyncio.to_thread(_kill_round, url, CLIENTS_PER_ROUND, certificate)
        # The dead clients' subscriptions are still held...
        await _wait(url, lambda _sessions, subs: subs >= CLIENTS_PER_ROUND, 5)
        # ...until their sessions' timeout has passed; then only the observer is left.
        await _wait(url, lambda sessions, subs: (sessions, subs) == (1, 0), SESSION_TIMEOUT_S + 20)
        after_round.append(_rss_kib(pid))

    print(
        f"gateways.mes RSS after each round of {CLIENTS_PER_ROUND} killed clients (KiB): "
        f"{after_round}"
    )
    growth = [later - earlier for earlier, later in itertools.pairwise(after_round)]
    assert all(step <= GROWTH_PER_ROUND_KIB for step in growth), (after_round, growth)
    assert cell.process.poll() is None, "the cell stopped"
