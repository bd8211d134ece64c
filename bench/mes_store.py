"""How fast the MES server stores job orders, against a bare asyncua method call in the same run.

`python -m bench.mes_store [N]` starts a `cell run --sim` and a bare asyncua server (one Echo
method, NoSecurity, its own process), then times on 127.0.0.1:

- a bare asyncua method call (Echo, NoSecurity, anonymous);
- a call our server refuses at once by argument validation (Store without its Comment):
  Basic256Sha256 SignAndEncrypt as user `mes`, no downstream call;
- Store-to-stored: a Store call until its GOOD answer, which the MES server gives only after
  the jobs service has stored the order (same secured session); and stored jobs per second,
  sequentially on one session (the MES pattern: asyncua serves one request at a time per
  connection).

The stored jobs are cancelled afterwards. The cell's anonymous user is read-only, so the job
numbers are over the encrypted channel a real MES uses.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

from asyncua import Client, ua
from asyncua.crypto.cert_gen import setup_self_signed_certificate
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from cryptography.x509.oid import ExtendedKeyUsageOID

ROOT = Path(__file__).resolve().parent.parent
ISA95_URI = "http://opcfoundation.org/UA/ISA95-JOBCONTROL_V2/"
JOBS_URI = "http://opcfoundation.org/UA/Machinery/Jobs/"
MACHINERY_URI = "http://opcfoundation.org/UA/Machinery/"
VENDOR_URI = "urn:cell-supervisor:opcua:cell"
CLIENT_URI = "urn:cell-supervisor:bench:mes-client"
ECHO_SERVER = textwrap.dedent(
    """
    import asyncio, sys
    from asyncua import Server, ua, uamethod

    @uamethod
    def echo(parent, value):
        return value

    async def main():
        server = Server()
        await server.init()
        server.set_endpoint(f"opc.tcp://127.0.0.1:{sys.argv[1]}/")
        server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        idx = await server.register_namespace("urn:bench:echo")
        async def echo_async(parent, value):
            return [value]
        await server.nodes.objects.add_method(
            idx, "Echo", echo_async, [ua.VariantType.Int64], [ua.VariantType.Int64]
        )
        async with server:
            print("ready", flush=True)
            await asyncio.Event().wait()

    asyncio.run(main())
    """
)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def _pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def _summary(name: str, samples_ms: list[float]) -> str:
    return (
        f"{name:<48} n={len(samples_ms):<5} median {_pct(samples_ms, 0.5):6.2f} ms  "
        f"p90 {_pct(samples_ms, 0.9):6.2f}  p99 {_pct(samples_ms, 0.99):6.2f}  "
        f"max {max(samples_ms):6.2f}"
    )


@contextlib.contextmanager
def _process(command: list[str], ready: str, log: Path, timeout_s: float) -> Iterator[None]:
    with log.open("w") as out:
        process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT)
    try:
        deadline = time.monotonic() + timeout_s
        while ready not in log.read_text():
            if process.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"{command[2:4]} did not start:\n{log.read_text()[-2000:]}")
            time.sleep(0.1)
        yield
    finally:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()


async def _secured_client(port: int, folder: Path) -> Client:
    client = Client(f"opc.tcp://127.0.0.1:{port}/", timeout=4)
    client.application_uri = CLIENT_URI
    cert, key = folder / "client.der", folder / "client.pem"
    await setup_self_signed_certificate(
        key,
        cert,
        CLIENT_URI,
        socket.gethostname(),
        [ExtendedKeyUsageOID.CLIENT_AUTH],
        {"commonName": "bench MES client"},
    )
    await client.set_security(SecurityPolicyBasic256Sha256, str(cert), str(key))
    client.set_user("mes")
    client.set_password("mes-sim")
    return client


async def _bare(port: int, count: int) -> list[float]:
    async with Client(f"opc.tcp://127.0.0.1:{port}/", timeout=4) as client:
        idx = await client.get_namespace_index("urn:bench:echo")
        method = await client.nodes.objects.get_child(f"{idx}:Echo")
        request = ua.CallMethodRequest(
            ObjectId=client.nodes.objects.nodeid,
            MethodId=method.nodeid,
            InputArguments=[ua.Variant(7, ua.VariantType.Int64)],
        )
        samples = []
        for i in range(count + 50):
            started = time.perf_counter()
            await client.uaclient.call([request])
            if i >= 50:
                samples.append((time.perf_counter() - started) * 1000)
        return samples


async def _mes(port: int, count: int, folder: Path) -> tuple[list[float], list[float], float]:
    client = await _secured_client(port, folder)
    async with client:
        await client.load_data_type_definitions()
        uris = await client.get_namespace_array()
        machinery, jobs, isa, vendor = (
            uris.index(u) for u in (MACHINERY_URI, JOBS_URI, ISA95_URI, VENDOR_URI)
        )
        control = await client.nodes.objects.get_child(
            [
                f"{machinery}:Machines",
                f"{vendor}:Cell1",
                f"{machinery}:MachineryBuildingBlocks",
                f"{jobs}:JobManagement",
                f"{jobs}:JobOrderControl",
            ]
        )
        store = await control.get_child(f"{isa}:Store")
        cancel = await control.get_child(f"{isa}:Cancel")
        comment = ua.Variant([ua.LocalizedText("bench")], ua.VariantType.LocalizedText)

        def order(job_id: str) -> ua.Variant:
            return ua.Variant(
                ua.ISA95JobOrderDataType(
                    JobOrderID=job_id,
                    WorkMasterID=[ua.ISA95WorkMasterDataType(ID="1")],
                    JobOrderParameters=[
                        ua.ISA95ParameterDataType(
                            ID="RunsPlanned", Value=ua.Variant(1, ua.VariantType.UInt32)
                        )
                    ],
                )
            )

        async def call(method: ua.NodeId, *inputs: ua.Variant) -> ua.CallMethodResult:
            request = ua.CallMethodRequest(
                ObjectId=control.nodeid, MethodId=method, InputArguments=list(inputs)
            )
            result: ua.CallMethodResult = (await client.uaclient.call([request]))[0]
            return result

        refused = []
        for i in range(count + 50):
            started = time.perf_counter()
            answer = await call(store.nodeid, order("X"))
            if i >= 50:
                refused.append((time.perf_counter() - started) * 1000)
        assert answer.StatusCode.name == "BadArgumentsMissing", answer.StatusCode

        stored = []
        ids = [f"BENCH-{os.getpid()}-{i}" for i in range(count)]
        run_started = time.perf_counter()
        for job_id in ids:
            started = time.perf_counter()
            answer = await call(store.nodeid, order(job_id), comment)
            stored.append((time.perf_counter() - started) * 1000)
            if not answer.StatusCode.is_good():
                raise RuntimeError(f"Store {job_id}: {answer.StatusCode} {answer.OutputArguments}")
        per_second = count / (time.perf_counter() - run_started)
        for job_id in ids:
            await call(cancel.nodeid, ua.Variant(job_id), comment)
        return refused, stored, per_second


async def _run(count: int) -> None:
    folder = Path(tempfile.mkdtemp(prefix="bench-mes-"))
    ports = {name: _free_port() for name in ("web", "opcua", "plc", "mockplc_opcua", "echo")}
    control = folder / "mockplc.sock"
    cell = [
        sys.executable, "-m", "cell", "run", "--sim",
        "--state-dir", str(folder / "state"),
        "--web-port", str(ports["web"]),
        "--opcua-port", str(ports["opcua"]),
        "--plc-port", str(ports["plc"]),
        "--mockplc-opcua-port", str(ports["mockplc_opcua"]),
        "--mockplc-control", str(control),
    ]  # fmt: skip
    echo = [sys.executable, "-c", ECHO_SERVER, str(ports["echo"])]
    with (
        _process(cell, "cell ready", folder / "cell.log", 90),
        _process(echo, "ready", folder / "echo.log", 30),
    ):
        bare = await _bare(ports["echo"], count)
        refused, stored, per_second = await _mes(ports["opcua"], count, folder)
    print(_summary("bare asyncua call (Echo, NoSecurity, anonymous)", bare))
    print(_summary("our server, refused by validation (SignAndEncrypt)", refused))
    print(_summary("Store to stored (SignAndEncrypt, user mes)", stored))
    print(f"{'stored jobs per second, one session, sequential':<48} {per_second:.0f}/s")
    print(f"{'bare calls per second, one session, sequential':<48} {1000 / _pct(bare, 0.5):.0f}/s")


def main() -> None:
    """Run the benchmark; the first argument is the number of timed calls (default 200)."""
    asyncio.run(_run(int(sys.argv[1]) if len(sys.argv) > 1 else 200))


if __name__ == "__main__":
    main()
