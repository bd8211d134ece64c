"""Safety state and cell status from one PLC status image (DESIGN §5), as pure functions.

Unknown is unsafe: a snapshot is `ok` only when every condition below is proven by a trusted
image. When the image itself cannot be trusted (wrong size, garbage values, unknown map
version, inverse copy mismatch, STATUS_VALID clear) the snapshot reports only that, with mode and
stop cause unknown, because the other bits of a corrupt image are not evidence of anything.

Heartbeat staleness is measured from the poll at which the gateway last SAW the counter change,
not from the PLC's own clock, so gateway poll jitter cannot make a live PLC look stale: the
counter is observed before it is judged, and a PLC scanning every 10 ms has always moved when
the next poll comes, however late. With a poll period P a counter that stops is reported stale
at most `threshold + P` after the poll that last saw it move (at most `threshold + 2P` after
its last real change, since that change is itself seen up to one poll late).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field

from cell import CellMode, CellStatus, RobotMode, SafetyReason, SafetySnapshot, StopCause
from gateways.plc._registers import (
    ACTIVE_PROGRAM,
    AT_HOME,
    CMD_ENABLED,
    COMM_WATCHDOG,
    CONVEYOR_STATE,
    CYCLE_COUNT,
    CYCLE_TIME_MS,
    ESTOP_OK,
    FAULT,
    GRIPPER_STATE,
    GUARD_DOOR_CLOSED,
    GUARD_LOCKED,
    HELD,
    LIGHT_CURTAIN_CLEAR,
    MAP_VERSION,
    MODE_AUTO,
    MODE_T1,
    MODE_T2,
    MOTORS_ON,
    MUTING_ACTIVE,
    PART_SENSORS,
    PARTS_BAD,
    PARTS_GOOD,
    PLC_HEARTBEAT,
    PLC_STATE,
    PLC_STATE_RUN,
    PLC_STATES,
    PROG_PAUSED,
    PROG_RUNNING,
    PROG_SEL_STATUS,
    ROBOT_FAULT_CODE,
    ROBOT_MODE,
    ROBOT_MODES,
    ROBOT_STATUS,
    SAFE_OUTPUTS_ON,
    SAFETY_EVENT_COUNTER,
    SAFETY_PLC_HEARTBEAT,
    SAFETY_PLC_OK,
    SAFETY_RESET_REQUIRED,
    SAFETY_STATUS,
    SAFETY_STATUS_INV,
    STATUS_BLOCK,
    STATUS_VALID,
    STOP_CAUSE,
    STOP_CAUSES,
    SUPERVISOR_SEEN,
    SUPPORTED_MAP_MAJOR,
    SYS_READY,
    U16_MASK,
    BitPoint,
    map_version_major,
)

DEFAULT_PLC_SCAN_PERIOD_S = 0.010
# Added to 3 scans: 3 x 10 ms + 70 ms = 100 ms. The margin covers PLC scan jitter and the
# multi-millisecond scheduler stalls measured on the test VMs (p99 up to 14 ms), with room.
HEARTBEAT_MARGIN_S = 0.070
# A status image older than this when judged is not evidence of the present. The link timeout
# (0.3 s) bounds a single read, so this mostly catches a stalled poller or a slow PLC.
DEFAULT_DATA_AGE_LIMIT_MS = 200
# After a failed or untrusted read, this long of trusted reads before safety may read ok again:
# under an exception storm or a flaky link the good reads between the bad ones prove nothing.
DEFAULT_STEADY_AFTER_S = 1.0


@dataclass(frozen=True, slots=True)
class SafetyLimits:
    """The time limits safety derivation judges freshness by."""

    plc_scan_period_s: float = DEFAULT_PLC_SCAN_PERIOD_S
    heartbeat_margin_s: float = HEARTBEAT_MARGIN_S
    data_age_limit_ms: int = DEFAULT_DATA_AGE_LIMIT_MS
    steady_after_s: float = DEFAULT_STEADY_AFTER_S

    @property
    def heartbeat_stale_after_ns(self) -> int:
        """A heartbeat unchanged for longer than this is stale (3 scans + margin)."""
        return round((3 * self.plc_scan_period_s + self.heartbeat_margin_s) * 1e9)


DEFAULT_LIMITS = SafetyLimits()


@dataclass(frozen=True, slots=True)
class CounterWatch:
    """What the gateway has seen of one life counter: its value and when it last changed."""

    value: int | None = None
    # None until a change has been seen: a counter seen once is not yet proven alive.
    changed_at_ns: int | None = None

    def observe(self, value: int, now_ns: int) -> CounterWatch:
        """The watch after seeing `value` at `now_ns` (any change counts, wraps included)."""
        if self.value is None:
            return CounterWatch(value, None)
        if value != self.value:
            return CounterWatch(value, now_ns)
        return self

    def fresh(self, now_ns: int, stale_after_ns: int) -> bool:
        """Whether a change was seen within `stale_after_ns` of `now_ns`."""
        return self.changed_at_ns is not None and now_ns - self.changed_at_ns <= stale_after_ns


@dataclass(frozen=True, slots=True)
class HeartbeatState:
    """The gateway's watch on the PLC's and the safety PLC's life counters."""

    plc: CounterWatch = field(default_factory=CounterWatch)
    safety_plc: CounterWatch = field(default_factory=CounterWatch)


def observe_heartbeats(
    state: HeartbeatState, image: Sequence[int] | None, now_ns: int
) -> HeartbeatState:
    """The heartbeat state after one poll; an untrusted image teaches nothing."""
    if image is None or image_problems(image):
        return state
    return HeartbeatState(
        plc=state.plc.observe(PLC_HEARTBEAT.value(image), now_ns),
        safety_plc=state.safety_plc.observe(SAFETY_PLC_HEARTBEAT.value(image), now_ns),
    )


@dataclass(frozen=True, slots=True)
class SafetyRequirement:
    """One SAFETY_STATUS bit that must be set (or clear) for the cell to be safe."""

    bit: BitPoint
    must_be_set: bool
    reason: SafetyReason


SAFETY_REQUIREMENTS: tuple[SafetyRequirement, ...] = (
    SafetyRequirement(ESTOP_OK, True, SafetyReason.ESTOP),
    SafetyRequirement(GUARD_DOOR_CLOSED, True, SafetyReason.GUARD_DOOR_OPEN),
    SafetyRequirement(GUARD_LOCKED, True, SafetyReason.GUARD_UNLOCKED),
    SafetyRequirement(LIGHT_CURTAIN_CLEAR, True, SafetyReason.LIGHT_CURTAIN_INTERRUPTED),
    SafetyRequirement(SAFETY_PLC_OK, True, SafetyReason.SAFETY_PLC_FAULT),
    SafetyRequirement(SAFETY_RESET_REQUIRED, False, SafetyReason.SAFETY_RESET_REQUIRED),
    SafetyRequirement(SAFE_OUTPUTS_ON, True, SafetyReason.SAFE_OUTPUTS_OFF),
    SafetyRequirement(MUTING_ACTIVE, False, SafetyReason.MUTING_ACTIVE),
)

_MODE_BITS: tuple[tuple[BitPoint, CellMode], ...] = (
    (MODE_AUTO, CellMode.AUTO),
    (MODE_T1, CellMode.T1),
    (MODE_T2, CellMode.T2),
)


def image_problems(image: Sequence[int]) -> tuple[SafetyReason, ...]:
    """Why an image cannot be trusted, or () when it can."""
    if len(image) != STATUS_BLOCK.count or any(
        not isinstance(word, int) or not 0 <= word <= U16_MASK for word in image
    ):
        return (SafetyReason.IMAGE_CORRUPT,)
    if map_version_major(MAP_VERSION.value(image)) != SUPPORTED_MAP_MAJOR:
        # Another layout: no other register can even be located, so nothing else is checked.
        return (SafetyReason.MAP_VERSION_UNKNOWN,)
    problems: list[SafetyReason] = []
    status = SAFETY_STATUS.value(image)
    out_of_range = (
        PLC_STATE.value(image) not in PLC_STATES
        or STOP_CAUSE.value(image) not in STOP_CAUSES
        or ROBOT_MODE.value(image) not in ROBOT_MODES
    )
    if SAFETY_STATUS_INV.value(image) != ~status & U16_MASK or out_of_range:
        problems.append(SafetyReason.IMAGE_CORRUPT)
    if not STATUS_VALID.is_set(status):
        problems.append(SafetyReason.STATUS_INVALID)
    return tuple(problems)


def mode_from_status(status: int) -> CellMode:
    """The operating mode from SAFETY_STATUS: exactly one mode bit, or unknown."""
    modes = [mode for bit, mode in _MODE_BITS if bit.is_set(status)]
    return modes[0] if len(modes) == 1 else CellMode.UNKNOWN


def _age_ms(now_ns: int, read_at_ns: int | None) -> int:
    return 0 if read_at_ns is None else max(0, (now_ns - read_at_ns) // 1_000_000)


def _in_order(found: set[SafetyReason]) -> tuple[SafetyReason, ...]:
    # Declaration order, so equal sets always compare (and display) the same.
    return tuple(reason for reason in SafetyReason if reason in found)


def derive_safety(
    image: Sequence[int] | None,
    *,
    previous: SafetySnapshot,
    heartbeats: HeartbeatState,
    now_ns: int,
    wall_ns: int,
    read_at_ns: int | None,
    link_up: bool,
    source: str,
    limits: SafetyLimits = DEFAULT_LIMITS,
    refused: str = "",
    untrusted_at_ns: int | None = None,
) -> SafetySnapshot:
    """The safety snapshot for one poll (DESIGN §5); `revision` +1 when anything but the data's
    age and time changed.

    `image` is the status block, or None when the read failed; `refused` is the refusal the PLC
    answered the read with, in words ("" when it did not refuse); `read_at_ns` is the monotonic
    time the read that produced the newest image was sent (None before the first), and
    `heartbeats` must already have observed `image`; `untrusted_at_ns` is the monotonic time of
    the newest poll whose read failed or whose image was not trusted (None when none has been).
    """
    age_ms = _age_ms(now_ns, read_at_ns)
    found: set[SafetyReason] = set()
    stop_cause = StopCause.UNKNOWN
    mode = CellMode.UNKNOWN
    event_counter = previous.event_counter
    detail = ""
    if image is None and link_up and refused:
        # The PLC answers but will not serve the block: the link works, the data is missing.
        found.add(SafetyReason.PLC_READ_REFUSED)
        detail = f"the PLC answered the status read with {refused}"
    elif not link_up or image is None:
        found.add(SafetyReason.LINK_DOWN)
        link_up = False
    else:
        found.update(image_problems(image))
        if age_ms > limits.data_age_limit_ms:
            found.add(SafetyReason.DATA_STALE)
        if not found & {
            SafetyReason.IMAGE_CORRUPT,
            SafetyReason.MAP_VERSION_UNKNOWN,
            SafetyReason.STATUS_INVALID,
        }:
            found.update(_unmet_conditions(image, heartbeats, now_ns, limits))
            steady_ns = round(limits.steady_after_s * 1e9)
            if untrusted_at_ns is not None and now_ns - untrusted_at_ns < steady_ns:
                found.add(SafetyReason.LINK_UNSTEADY)
                # Constant while it lasts: a detail that counted up would be a change each poll.
                detail = (
                    f"a read failed or was untrusted less than {steady_ns // 1_000_000} ms ago; "
                    "ok again after that long of trusted reads"
                )
            status = SAFETY_STATUS.value(image)
            mode = mode_from_status(status)
            stop_cause = STOP_CAUSES[STOP_CAUSE.value(image)]
            event_counter = SAFETY_EVENT_COUNTER.value(image)
    reasons = _in_order(found)
    candidate = SafetySnapshot(
        revision=previous.revision,
        ok=not reasons,
        reasons=reasons,
        stop_cause=stop_cause,
        mode=mode,
        age_ms=age_ms,
        source=source,
        taken_at_ns=wall_ns,
        event_counter=event_counter,
        link_up=link_up,
        checked_at_mono_ns=now_ns,
        detail=detail,
    )
    unchanged = candidate == dataclasses.replace(
        previous,
        age_ms=age_ms,
        taken_at_ns=wall_ns,
        revision=previous.revision,
        checked_at_mono_ns=now_ns,
    )
    return (
        candidate if unchanged else dataclasses.replace(candidate, revision=previous.revision + 1)
    )


def _unmet_conditions(
    image: Sequence[int], heartbeats: HeartbeatState, now_ns: int, limits: SafetyLimits
) -> set[SafetyReason]:
    status = SAFETY_STATUS.value(image)
    unmet = {
        requirement.reason
        for requirement in SAFETY_REQUIREMENTS
        if requirement.bit.is_set(status) != requirement.must_be_set
    }
    if mode_from_status(status) is CellMode.UNKNOWN:
        unmet.add(SafetyReason.MODE_UNKNOWN)
    if PLC_STATE.value(image) != PLC_STATE_RUN:
        unmet.add(SafetyReason.PLC_NOT_RUNNING)
    stale_after_ns = limits.heartbeat_stale_after_ns
    if not heartbeats.plc.fresh(now_ns, stale_after_ns):
        unmet.add(SafetyReason.PLC_HEARTBEAT_STALE)
    if not heartbeats.safety_plc.fresh(now_ns, stale_after_ns):
        unmet.add(SafetyReason.SAFETY_PLC_HEARTBEAT_STALE)
    if not SUPERVISOR_SEEN.is_set(COMM_WATCHDOG.value(image)):
        unmet.add(SafetyReason.SUPERVISOR_HEARTBEAT_NOT_SEEN)
    return unmet


def derive_cell_status(
    image: Sequence[int] | None,
    *,
    previous: CellStatus,
    now_ns: int,
    wall_ns: int,
    read_at_ns: int | None,
    link_up: bool,
    link_since_ns: int,
    refused: str = "",
) -> CellStatus:
    """The cell status for one poll; `revision` +1 when anything but the data's age and time
    changed.

    Without a readable image (link down, read refused, wrong size, unknown map version, corrupt)
    every field reads as unknown (`known` False), because stale values such as "running" would
    mislead more than they inform; `link_up` then says whether the PLC still answers.
    """
    age_ms = _age_ms(now_ns, read_at_ns)
    usable = (
        link_up
        and image is not None
        and not {SafetyReason.IMAGE_CORRUPT, SafetyReason.MAP_VERSION_UNKNOWN}
        & set(image_problems(image))
    )
    if image is None or not usable:
        candidate = dataclasses.replace(
            CellStatus.unknown(),
            link_up=link_up and (image is not None or bool(refused)),
            link_since_ns=link_since_ns,
        )
    else:
        robot = ROBOT_STATUS.value(image)
        candidate = CellStatus(
            revision=0,
            link_up=True,
            link_since_ns=link_since_ns,
            plc_state=PLC_STATE.value(image),
            # An out-of-range mode is garbage (the safety snapshot says so); nothing is known.
            robot_mode=ROBOT_MODES.get(ROBOT_MODE.value(image), RobotMode.DISCONNECTED),
            cmd_enabled=CMD_ENABLED.is_set(robot),
            sys_ready=SYS_READY.is_set(robot),
            program_running=PROG_RUNNING.is_set(robot),
            program_paused=PROG_PAUSED.is_set(robot),
            held=HELD.is_set(robot),
            faulted=FAULT.is_set(robot),
            at_home=AT_HOME.is_set(robot),
            motors_on=MOTORS_ON.is_set(robot),
            active_program=ACTIVE_PROGRAM.value(image),
            cycle_count=CYCLE_COUNT.value(image),
            cycle_time_ms=CYCLE_TIME_MS.value(image),
            robot_fault_code=ROBOT_FAULT_CODE.value(image),
            gripper_state=GRIPPER_STATE.value(image),
            conveyor_state=CONVEYOR_STATE.value(image),
            part_sensors=PART_SENSORS.value(image),
            parts_good=PARTS_GOOD.value(image),
            parts_bad=PARTS_BAD.value(image),
            comm_watchdog_ok=SUPERVISOR_SEEN.is_set(COMM_WATCHDOG.value(image)),
            age_ms=0,
            prog_sel_status=PROG_SEL_STATUS.value(image),
            taken_at_ns=0,
            known=True,
        )
    read_at_mono_ns = (read_at_ns or 0) if candidate.known else 0
    candidate = dataclasses.replace(
        candidate,
        revision=previous.revision,
        age_ms=age_ms,
        taken_at_ns=wall_ns,
        read_at_mono_ns=read_at_mono_ns,
        stop_undelivered=previous.stop_undelivered,
    )
    unchanged = candidate == dataclasses.replace(
        previous, age_ms=age_ms, taken_at_ns=wall_ns, read_at_mono_ns=read_at_mono_ns
    )
    if unchanged:
        # Same fields: keep the read they were first seen in (see CellStatus.read_at_mono_ns).
        return dataclasses.replace(candidate, read_at_mono_ns=previous.read_at_mono_ns)
    return dataclasses.replace(candidate, revision=previous.revision + 1)
