"""The OPC UA link to the cell PLC: a subscription keeps the status image current, with its own
staleness check and reconnect; reads back and writes go as OPC UA Read and Write.

The PLC serves the register map of DESIGN §4.1 as variables of namespace
`urn:cell-supervisor:mockplc`: `Status` (UInt16[40], registers 0..39, updated whole once per
scan) and one variable per point, named as in the map. This is the only module that imports
asyncua for the PLC, and `_request` is the only place its errors become gateway errors.

Staleness: the subscription publishes at the poll period and sends a keep-alive after
`KEEPALIVE_COUNT` empty intervals, so a live PLC is heard from at least that often. A status
read returns the image at once while the last publish is recent; otherwise it waits for the
next one (the poller's data-age watch reports DATA_STALE meanwhile, as for a Modbus read that
hangs), and when nothing at all arrives within `stale_after_s` the link counts as broken
(LINK_DOWN) and reconnects with back-off.

Security (`_opcua_security`): with an `OpcUaClientSecurity` every connection is SignAndEncrypt
with the PLC's certificate pinned; without one only NoSecurity, which only the simulator's
loopback mock may use (`allow_no_security`). A connection refused for a security reason (an
untrusted PLC certificate, no secure endpoint, the PLC refusing our certificate or user) is
logged once per distinct reason, however often the reconnect loop meets it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Sequence
from typing import Any

from asyncua import Client, ua
from asyncua.ua.uaerrors import UaError, UaStatusCodeError

from cell import Clock
from gateways.plc._errors import (
    PlcImageError,
    PlcLinkError,
    PlcSecurityError,
    PlcStatusRefusal,
    PlcTimeoutError,
)
from gateways.plc._lifecycle import LinkHealth, ReconnectingLink
from gateways.plc._opcua_security import (
    REFUSED_BY_PLC,
    OpcUaClientSecurity,
    describe_refusal,
    secure_client,
)
from gateways.plc._registers import REGISTER_MAP, STATUS_BLOCK, U16_MASK

_log = logging.getLogger(__name__)
# asyncua's client logs with a traceback a publish answer it cannot decode and a session it
# cannot close on a broken connection, and its reconnect supervisor an iteration a hostile answer
# broke, then carries on; from the PLC that is a malformed answer or a dead link, the link's
# business (it breaks and reconnects, logging that once), so those lines are kept without the
# traceback.
_ASYNCUA_CLIENT_LOGS = (
    logging.getLogger("asyncua.client.ua_session.UaSession"),
    logging.getLogger("asyncua.client.client"),
)
_EXPECTED_FROM_A_BAD_LINK = (
    "Error parsing",
    "close_session raised during disconnect",
    "Connection supervisor iteration crashed",
)


class _LinkErrorsInOneLine(logging.Filter):
    """Turns those asyncua exception records into one-line warnings naming the exception."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and record.getMessage().startswith(_EXPECTED_FROM_A_BAD_LINK):
            error = record.exc_info[1]
            record.msg = f"{record.getMessage()} ({error!r})"
            record.args = ()
            record.exc_info = None
            record.exc_text = None
            record.levelno, record.levelname = logging.WARNING, "WARNING"
        return True


_LINK_ERRORS_IN_ONE_LINE = _LinkErrorsInOneLine()

NAMESPACE_URI = "urn:cell-supervisor:mockplc"
STATUS_VARIABLE = "Status"
DEFAULT_TIMEOUT_S = 0.3
DEFAULT_PUBLISHING_INTERVAL_S = 0.02
# A keep-alive after this many empty publishing intervals (100 ms at 20 ms).
KEEPALIVE_COUNT = 5
# Longer than a keep-alive period and the poller's 200 ms data age limit, so a silent PLC
# reads as DATA_STALE first and LINK_DOWN after, as a Modbus PLC that stops answering does.
DEFAULT_STALE_AFTER_S = 0.5
DEFAULT_RECONNECT_DELAY_S = 0.1
DEFAULT_RECONNECT_DELAY_MAX_S = 2.0
_WAIT_STEP_S = 0.002
# Service faults that mean the session is gone rather than the request refused.
_SESSION_LOST = frozenset(
    {
        ua.StatusCodes.BadSessionIdInvalid,
        ua.StatusCodes.BadSessionClosed,
        ua.StatusCodes.BadSessionNotActivated,
        ua.StatusCodes.BadSecureChannelIdInvalid,
        ua.StatusCodes.BadSecureChannelClosed,
        ua.StatusCodes.BadConnectionClosed,
        ua.StatusCodes.BadServerHalted,
        ua.StatusCodes.BadShutdown,
    }
)
# Single-word points by register address: what read_back and write_block address.
_VARIABLE_AT: dict[int, str] = {p.address: p.name for p in REGISTER_MAP if p.words == 1}


class OpcUaPlcLink(ReconnectingLink):
    """An async context manager owning the one OPC UA session to the PLC (a `PlcLink`).

    Like the Modbus link, a request never waits for a reconnect: while the link is down every
    call raises `PlcLinkError` at once, a background task reconnects with exponential
    back-off, and the break and the recovery are each logged once. It is up while the session
    works and the subscription is alive.
    """

    def __init__(
        self,
        endpoint: str,
        *,
        clock: Clock,
        allow_no_security: bool,
        security: OpcUaClientSecurity | None = None,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        publishing_interval_s: float = DEFAULT_PUBLISHING_INTERVAL_S,
        stale_after_s: float = DEFAULT_STALE_AFTER_S,
        reconnect_delay_s: float = DEFAULT_RECONNECT_DELAY_S,
        reconnect_delay_max_s: float = DEFAULT_RECONNECT_DELAY_MAX_S,
    ) -> None:
        if security is None and not allow_no_security:
            # Never fall back to an unauthenticated, unencrypted session on a real cell.
            raise ValueError(
                "an OPC UA PLC link without security is only for the simulator's loopback "
                "mock; a real PLC needs SignAndEncrypt with certificates ([plc] opcua_security)"
            )
        keepalive_s = publishing_interval_s * KEEPALIVE_COUNT
        if timeout_s <= 0 or publishing_interval_s <= 0 or stale_after_s <= keepalive_s:
            raise ValueError("timeouts must be positive and stale_after_s above a keep-alive")
        if reconnect_delay_s <= 0 or reconnect_delay_max_s < reconnect_delay_s:
            raise ValueError("reconnect delays must be positive, max >= min")
        super().__init__(
            LinkHealth(
                endpoint,
                clock=clock,
                log=_log,
                reconnect_delay_s=reconnect_delay_s,
                reconnect_delay_max_s=reconnect_delay_max_s,
            )
        )
        self._endpoint = endpoint
        self._clock = clock
        self._security = security
        self._policy = "None"
        # The last security refusal logged, so a reconnect loop says it once.
        self._refusal_logged = ""
        self._timeout_s = timeout_s
        self._publishing_interval_s = publishing_interval_s
        # A read is answered from the image while the last publish is this recent: three
        # intervals, well inside the 100 ms heartbeat staleness, so a live PLC always is.
        self._fresh_ns = round(3 * publishing_interval_s * 1e9)
        self._stale_after_ns = round(stale_after_s * 1e9)
        self._client: Any = None
        self._namespace = 0
        self._image: tuple[int, ...] | None = None
        self._first_image = asyncio.Event()
        self._subscription_id = -1
        self._last_publish_ns = 0
        self._publishes = 0

    @property
    def security_policy(self) -> str:
        """The security policy of the current (or last) session: "None" or the policy name."""
        return self._policy

    @property
    def publishes(self) -> int:
        """Publish responses (data changes and keep-alives) received so far."""
        return self._publishes

    async def _start(self) -> None:
        for logger in _ASYNCUA_CLIENT_LOGS:
            logger.addFilter(_LINK_ERRORS_IN_ONE_LINE)
        self._health.starting()
        if await self._connect():
            _log.info(
                "PLC link %s connected (security %s)",
                self.address,
                self._policy,
                extra={"plc": self.address, "security_policy": self._policy},
            )
        else:
            # A security refusal is logged already, once.
            self._health.down_at_start(logged=self._health.cause == self._refusal_logged)
        self._spawn(self._health.keep_connected(self._connect), name="plc-opcua-reconnect")
        self._spawn(self._watch_publishes(), name="plc-opcua-staleness")

    async def _release(self) -> None:
        await self._drop_client()

    # -- the PlcLink protocol ----------------------------------------------------------------

    async def read_status_block(self) -> tuple[int, ...]:
        """The status block (registers 0..39) as the subscription last delivered it.

        At once while the subscription is fresh; otherwise wait for its next publish, and
        declare the link broken when none comes within the staleness bound.
        """
        seen = self._publishes
        while True:
            if not self._health.is_up or self._image is None:
                raise PlcLinkError(self._health.down_text())
            now_ns = self._clock.monotonic_ns()
            silent_ns = now_ns - self._last_publish_ns
            if silent_ns <= self._fresh_ns or self._publishes != seen:
                return self._image
            if silent_ns > self._stale_after_ns:
                error = PlcTimeoutError(self._silence_text(silent_ns))
                await self._mark_broken(str(error))
                raise error
            await self._clock.sleep(_WAIT_STEP_S)

    async def read_back(self, address: int, count: int) -> tuple[int, ...]:
        """Read `count` registers from `address` in one OPC UA Read."""
        if count <= 0 or address < 0 or address + count > U16_MASK + 1:
            raise ValueError(f"cannot read {count} registers at {address}")
        if address + count <= STATUS_BLOCK.count:
            node_ids = [ua.NodeId(STATUS_VARIABLE, self._namespace)]
        else:
            node_ids = [self._node(a) for a in range(address, address + count)]
        reads = [ua.ReadValueId(NodeId=n, AttributeId=ua.AttributeIds.Value) for n in node_ids]
        what = f"read of {count} registers at {address}"
        values = await self._request(what, "read", ua.ReadParameters(NodesToRead=reads))
        words: list[Any] = []
        for value in values:
            if value.StatusCode is not None and not value.StatusCode.is_good():
                raise PlcStatusRefusal(
                    f"{what}: the PLC answered {value.StatusCode.name}",
                    status_code=value.StatusCode.value,
                    status_name=value.StatusCode.name,
                )
            data = value.Value.Value if value.Value is not None else None
            words.extend(data if isinstance(data, list) else [data])
        if len(node_ids) == 1 and address + count <= STATUS_BLOCK.count:
            words = words[address : address + count]
        if len(words) != count or any(not isinstance(w, int) for w in words):
            raise PlcImageError(f"{what}: the PLC returned {words!r}")
        return tuple(int(w) for w in words)

    async def write_block(self, address: int, values: Sequence[int]) -> None:
        """Write `values` from `address` in one OPC UA Write (one request, like FC16)."""
        words = [int(value) for value in values]
        if not words or any(not 0 <= word <= U16_MASK for word in words):
            raise ValueError(f"cannot write {words} at {address}")
        nodes = [
            ua.WriteValue(
                NodeId=self._node(address + offset),
                AttributeId=ua.AttributeIds.Value,
                Value=ua.DataValue(ua.Variant(word, ua.VariantType.UInt16)),
            )
            for offset, word in enumerate(words)
        ]
        what = f"write of {len(words)} registers at {address}"
        codes = await self._request(what, "write", ua.WriteParameters(NodesToWrite=nodes))
        refused = [code for code in codes if not code.is_good()]
        if refused:
            raise PlcStatusRefusal(
                f"{what}: the PLC answered {refused[-1].name}",
                status_code=refused[-1].value,
                status_name=refused[-1].name,
            )

    # -- internals ---------------------------------------------------------------------------

    async def write_urgent(self, address: int, values: Sequence[int]) -> None:
        """A stop's write: OPC UA answers requests of one session concurrently, so the normal
        write never queues behind a poll."""
        await self.write_block(address, values)

    def _node(self, address: int) -> ua.NodeId:
        name = _VARIABLE_AT.get(address)
        if name is None:
            raise ValueError(f"register {address} has no OPC UA variable")
        return ua.NodeId(name, self._namespace)

    async def _request(self, what: str, service: str, params: Any) -> Any:
        """Run one Read or Write; the one place asyncua errors become gateway errors."""
        client = self._client
        if not self._health.is_up or client is None:
            raise PlcLinkError(self._health.down_text())
        self._health.counted_request()
        try:
            call = client.uaclient.read if service == "read" else client.uaclient.write
            return await asyncio.wait_for(call(params), self._timeout_s)
        except UaStatusCodeError as err:
            code = ua.StatusCode(err.code)
            if code.value in _SESSION_LOST:
                # The session itself is gone (PLC restarted): only a new one helps.
                lost = PlcLinkError(f"{what}: the PLC answered {code.name}")
                await self._mark_broken(str(lost))
                raise lost from err
            # A service fault: the PLC answered and refused the whole request.
            self._health.counted_failure()
            raise PlcStatusRefusal(
                f"{what}: the PLC answered {code.name}",
                status_code=code.value,
                status_name=code.name,
            ) from err
        except TimeoutError as err:
            error: PlcLinkError = PlcTimeoutError(f"{what}: timed out")
            await self._mark_broken(str(error))
            raise error from err
        except (UaError, OSError, ConnectionError) as err:
            error = PlcLinkError(f"{what}: {err!r}")
            await self._mark_broken(str(error))
            raise error from err

    def _on_publish(self, result: ua.PublishResult) -> None:
        """Every publish response: a data change carries the new image, a keep-alive none."""
        if result.SubscriptionId != self._subscription_id:
            return
        image: tuple[int, ...] | None = None
        for notification in result.NotificationMessage.NotificationData or ():
            if isinstance(notification, ua.DataChangeNotification):
                for item in notification.MonitoredItems:
                    value = item.Value
                    data = value.Value.Value if value is not None and value.Value else None
                    if isinstance(data, list):
                        image = tuple(int(word) for word in data)
        self._last_publish_ns = self._clock.monotonic_ns()
        self._publishes += 1
        if image is not None:
            # The poller judges size and content, as it does for a Modbus reply.
            self._image = image
            self._first_image.set()

    async def _on_connection_lost(self, exc: Exception) -> None:
        await self._mark_broken(f"the PLC closed the session ({exc!r})")

    def _silence_text(self, silent_ns: int) -> str:
        return f"no data change or keep-alive from the PLC for {silent_ns // 1_000_000} ms"

    async def _mark_broken(self, cause: str) -> None:
        if self._health.broke(cause):
            await self._drop_client()

    async def _drop_client(self) -> None:
        client, self._client = self._client, None
        self._image = None
        if client is None:
            return
        client.connection_lost_callback = None
        # A polite close when the PLC still answers; a silent one must not hold us up.
        with contextlib.suppress(Exception):
            await asyncio.wait_for(client.disconnect(), self._timeout_s)
        with contextlib.suppress(Exception):
            client.disconnect_socket()

    async def _connect(self) -> bool:
        """One connection attempt, proven by the first published image; True when up."""
        await self._drop_client()
        client = Client(self._endpoint, timeout=self._timeout_s)
        client.session_timeout = 10_000
        self._client = client
        try:
            if self._security is not None:
                # Discovery and the certificate check, then a session with that one pinned.
                self._policy = await asyncio.wait_for(
                    secure_client(
                        client,
                        self._security,
                        self._endpoint,
                        timeout_s=self._timeout_s,
                        clock=self._clock,
                    ),
                    4 * self._timeout_s,
                )
            await asyncio.wait_for(client.connect(), 4 * self._timeout_s)
            self._namespace = await asyncio.wait_for(
                client.get_namespace_index(NAMESPACE_URI), self._timeout_s
            )
            self._first_image.clear()
            await asyncio.wait_for(self._subscribe(client), 2 * self._timeout_s)
            # Network time, not the injected clock: this waits for bytes, like a timeout.
            await asyncio.wait_for(self._first_image.wait(), self._stale_after_ns / 1e9)
        except PlcSecurityError as err:
            await self._refused(str(err))
            return False
        except UaStatusCodeError as err:
            if err.code in REFUSED_BY_PLC:
                await self._refused(describe_refusal(err.code))
                return False
            self._health.attempt_failed(f"cannot connect: {err!r}")
            await self._drop_client()
            return False
        except (TimeoutError, UaError, OSError, ConnectionError, ValueError) as err:
            self._health.attempt_failed(f"cannot connect: {err!r}")
            await self._drop_client()
            return False
        client.connection_lost_callback = self._on_connection_lost
        self._refusal_logged = ""
        self._health.connected()
        return True

    async def _refused(self, reason: str) -> None:
        """A connection refused for a security reason: no session; say why once."""
        cause = f"cannot connect: {reason}"
        self._health.attempt_failed(cause)
        await self._drop_client()
        if cause != self._refusal_logged:
            self._refusal_logged = cause
            _log.error(
                "PLC link %s refused: %s",
                self.address,
                reason,
                extra={"plc": self.address, "security_refusal": True},
            )

    async def _subscribe(self, client: Any) -> None:
        params = ua.CreateSubscriptionParameters(
            RequestedPublishingInterval=self._publishing_interval_s * 1000,
            RequestedLifetimeCount=KEEPALIVE_COUNT * 30,
            RequestedMaxKeepAliveCount=KEEPALIVE_COUNT,
            MaxNotificationsPerPublish=0,
            PublishingEnabled=True,
            Priority=0,
        )
        self._last_publish_ns = self._clock.monotonic_ns()
        created = await client.uaclient.create_subscription(params, self._on_publish)
        self._subscription_id = created.SubscriptionId
        item = ua.MonitoredItemCreateRequest(
            ItemToMonitor=ua.ReadValueId(
                NodeId=ua.NodeId(STATUS_VARIABLE, self._namespace),
                AttributeId=ua.AttributeIds.Value,
            ),
            MonitoringMode=ua.MonitoringMode.Reporting,
            RequestedParameters=ua.MonitoringParameters(
                ClientHandle=1, SamplingInterval=0, QueueSize=1, DiscardOldest=True
            ),
        )
        results = await client.uaclient.create_monitored_items(
            ua.CreateMonitoredItemsParameters(
                SubscriptionId=created.SubscriptionId,
                TimestampsToReturn=ua.TimestampsToReturn.Neither,
                ItemsToCreate=[item],
            )
        )
        results[0].StatusCode.check()

    async def _watch_publishes(self) -> None:
        """Declare the link broken when the subscription falls silent, read or no read."""
        while not self._closed:  # not only cancellation: see PlcPoller's loops for why
            await self._clock.sleep(self._publishing_interval_s)
            silent_ns = self._clock.monotonic_ns() - self._last_publish_ns
            if self._health.is_up and silent_ns > self._stale_after_ns:
                await self._mark_broken(self._silence_text(silent_ns))
