"""The onboard computer's MAVLink link to its autopilot (PX4 or ArduPilot), with no I/O: bytes and time in,
bytes and events out.

Theory of operation
-------------------
`LinkCore` owns one `MavCodec` (framing, signing, our ids). The adapter feeds it what arrives
(``receive_data`` for TCP/serial, ``receive_datagram`` for UDP, or ``handle_message`` for decoded messages),
calls ``tick`` every few milliseconds, and writes what ``take_frames`` returns; ``take_events`` says what
happened. Every entry point takes the adapter's *wall* clock ``wall_s`` (monotonic seconds). The core never
reads a clock.

**Vehicle time.** Timeouts run on the vehicle's clock, measured from the ``time_boot_ms`` of received
telemetry (ATTITUDE, LOCAL_POSITION_NED, ...), so a simulator running at 50x real time, in lockstep or
slower than real time gets the same behaviour as a real vehicle (ArduPilot SITL ``--speedup`` runs every
timer on simulated time, too). Each deadline also has a wall-clock safety net (``wall_timeout_factor`` times
longer) so that a vehicle that stops talking cannot hang a procedure. Before the first timestamped message
(ArduPilot sends only HEARTBEAT until asked) deadlines count wall time, and switch to vehicle time for the
rest of their duration once the vehicle clock is known.

**Discovery.** The first HEARTBEAT from component 1 of a real autopilot (not a GCS, not autopilot INVALID)
fixes the vehicle (sysid, flavour from ``autopilot``: 12 PX4, 3 ArduPilot, or the configured override).
Frames from anyone else, malformed values and garbage between frames are counted and dropped. We announce
ourselves with a 1 Hz HEARTBEAT as an onboard controller (type 18, autopilot 8), sysid = the vehicle's,
compid 191 by default.

**Streams.** ArduPilot sends nothing unasked, PX4 not at our rates: every stream we need is requested with
SET_MESSAGE_INTERVAL and re-requested whenever it has not been seen for ``stream_timeout_s``; HOME_POSITION
is requested with REQUEST_MESSAGE until it arrives.

**Samples and lockstep.** Every LOCAL_POSITION_NED becomes a `Sample`. Each one is answered with a
SET_POSITION_TARGET_LOCAL_NED stamped with the sample's ``time_boot_ms``: by the application while it has
control (`take_control` .. `release_control`, `NewSample` events, `answer`), otherwise at once by the core
with a hold-position setpoint (which the vehicle stores but only acts on in OFFBOARD / GUIDED). A lockstep
simulator steps only when the newest position telemetry has been answered, so answering every sample keeps
it deterministic and never waiting on its grace period.

**Commands** (COMMAND_LONG) are retried until a matching COMMAND_ACK (command id, target = us or 0) arrives:
``command_attempts`` sends ``command_timeout_s`` of vehicle time apart, ``confirmation`` counting up;
IN_PROGRESS extends the wait. One command per command id is in flight at a time (an ACK names only the id).

**Actions** (`wait_ready`, `arm`, `takeoff`, `start_offboard`, `land`, `return_to_launch`, `disarm`,
`set_mode`) are small procedures, written as generators that yield "wait for this ACK" / "wait until this
holds or this deadline" steps; one runs at a time (a new one cancels the old) and ends with
`ActionFinished`. Flavour rules (mavlink-vehicle.md §2c, §2d, §4, §9):

* PX4: NAV_TAKEOFF with param7 = AMSL (home + relative), the vehicle climbs in AUTO.TAKEOFF then holds;
  OFFBOARD (DO_SET_MODE 6) only after setpoints have been streaming, confirmed by the HEARTBEAT.
* ArduPilot: GUIDED (DO_SET_MODE p2=4) before arming, NAV_TAKEOFF with param7 relative; GUIDED is the
  offboard mode. During the climb we hold at the takeoff target (a GUIDED position target is acted on).

**Operator takeover.** While we fly, a mode outside the set our own actions lead to (e.g. a GCS switching to
Hold, RTL or Land, or a failsafe leaving OFFBOARD) or an uncommanded disarm is reported as `OperatorTakeover`;
the running action is cancelled and the core stops asserting anything until the application acts again.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Callable, Generator
from dataclasses import dataclass

from onboard.vehicle.telemetry import (
    AccelerationSetpoint,
    Attitude,
    Battery,
    GlobalPosition,
    Home,
    LandedState,
    PositionSetpoint,
    Sample,
    Setpoint,
    VehicleState,
    VelocitySetpoint,
)
from skybid import flavors, frames
from skybid.flavors import Flavor, FlightMode
from skybid.mavcodec import CodecStats, MavCodec, MAVLinkMessage, SigningConfig

# -- MAVLink numbers (common.xml) ----------------------------------------------------------------------------
MSG_HEARTBEAT, MSG_SYS_STATUS, MSG_SYSTEM_TIME = 0, 1, 2
MSG_ATTITUDE, MSG_ATTITUDE_QUATERNION, MSG_LOCAL_POSITION_NED, MSG_GLOBAL_POSITION_INT = 30, 31, 32, 33
MSG_BATTERY_STATUS, MSG_HOME_POSITION, MSG_EXTENDED_SYS_STATE = 147, 242, 245

CMD_NAV_RETURN_TO_LAUNCH, CMD_NAV_LAND, CMD_NAV_TAKEOFF = 20, 21, 22
CMD_DO_SET_MODE, CMD_ARM_DISARM = 176, 400
CMD_SET_MESSAGE_INTERVAL, CMD_REQUEST_MESSAGE = 511, 512

MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER = 6, 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE, MAV_STATE_POWEROFF = 4, 7
MAV_FRAME_LOCAL_NED = 1
MAV_COMP_ID_AUTOPILOT1 = 1
MAV_COMP_ID_ONBOARD_COMPUTER = 191
MAV_RESULT_IN_PROGRESS = 5
SYS_STATUS_PREARM_CHECK = 0x10000000
MODE_FLAG_CUSTOM_MODE_ENABLED = flavors.MODE_FLAG_CUSTOM_MODE_ENABLED
MODE_FLAG_SAFETY_ARMED = flavors.MODE_FLAG_SAFETY_ARMED

# SET_POSITION_TARGET_*.type_mask bits (1 = ignore): 0-2 position, 3-5 velocity, 6-8 acceleration,
# 9 FORCE (acceleration is a force), 10 yaw, 11 yaw rate.
_IGNORE_POS, _IGNORE_VEL, _IGNORE_ACC = 0x007, 0x038, 0x1C0
_IGNORE_YAW, _IGNORE_YAW_RATE = 0x400, 0x800
#: Acceleration + yaw (pos, vel, yaw rate ignored; FORCE clear) = 0x083F; without yaw 0x0C3F (MAVSDK's).
MASK_ACCELERATION_YAW = _IGNORE_POS | _IGNORE_VEL | _IGNORE_YAW_RATE
#: Velocity + yaw = 0x09C7; without yaw 0x0DC7 (ArduPilot's documented velocity mask).
MASK_VELOCITY_YAW = _IGNORE_POS | _IGNORE_ACC | _IGNORE_YAW_RATE
#: Position + yaw = 0x09F8; without yaw 0x0DF8.
MASK_POSITION_YAW = _IGNORE_VEL | _IGNORE_ACC | _IGNORE_YAW_RATE

_REBOOT_BACKSTEP_MS = 2000  # time_boot_ms going back further than this means the vehicle rebooted


class LinkConfigError(ValueError):
    """A `LinkConfig` value that cannot work."""


class LocalProtocolError(RuntimeError):
    """The application asked the link for something it cannot do in its current state."""


@dataclass(frozen=True, slots=True)
class LinkConfig:
    """How the onboard link talks to its autopilot. All durations are *vehicle* time unless named ``_wall_``.

    Parameters
    ----------
    vehicle_sysid:
        Only talk to this system (None: the first autopilot heard).
    own_sysid, own_compid:
        Our ids; ``own_sysid`` None = the vehicle's sysid (the MAVLink convention for a companion computer).
    flavor:
        Override the flavour read from HEARTBEAT.autopilot.
    control_rate_hz:
        LOCAL_POSITION_NED rate requested, i.e. the rate samples arrive and setpoints go out.
    attitude_rate_hz, status_rate_hz, battery_rate_hz, global_position_rate_hz:
        Rates of ATTITUDE (10-50 Hz), SYS_STATUS + EXTENDED_SYS_STATE, BATTERY_STATUS, GLOBAL_POSITION_INT.
    command_timeout_s, command_attempts, in_progress_timeout_s:
        COMMAND_LONG retry policy (MAVSDK: 0.5 s, 4 sends; a slow link needs more).
    wall_timeout_factor:
        Every deadline of D vehicle seconds also expires after ``factor * D`` wall seconds.
    link_timeout_s, silence_timeout_wall_s:
        Link lost after this long without a HEARTBEAT (vehicle time) or without any frame (wall time).
    stream_timeout_s, home_request_interval_s:
        Re-request a stream not seen for this long; re-request HOME_POSITION this often until it arrives.
    ready_timeout_s, arm_timeout_s, arm_retry_interval_s, mode_timeout_s, takeoff_timeout_s, land_timeout_s:
        Action deadlines (ArduPilot's EKF needs ~40 s after boot before it can arm).
    takeoff_tolerance_m:
        Takeoff is done within this distance below the target altitude.
    offboard_prestream_s:
        PX4: setpoints must have streamed this long before OFFBOARD is requested.
    guided_takeoff_hold:
        ArduPilot: keep answering samples (with a hold at the takeoff target) during the GUIDED takeoff.
        Off by default because a real ArduCopter treats any SET_POSITION_TARGET in GUIDED as a new target
        (``ModeGuided::set_destination`` leaves the TakeOff sub-mode), so a copter still on the ground stays
        at ground idle. `skybid sim` does not model that; turn it on there for a lockstep run that never
        waits on its grace period.
    signing:
        MAVLink 2 signing (sign outgoing; with ``accept_unsigned=False`` unsigned input is dropped).
    resume_after_link_loss:
        When the link was lost while we flew the vehicle and its failsafe changed the mode meanwhile (PX4:
        COM_OF_LOSS_T then COM_OBL_RC_ACT, e.g. Hold), re-enter the offboard mode once the link is back, if
        the vehicle is still armed and flying (`FailsafeResume`; a failed re-entry is an `OperatorTakeover`).
    """

    vehicle_sysid: int | None = None
    own_sysid: int | None = None
    own_compid: int = MAV_COMP_ID_ONBOARD_COMPUTER
    flavor: Flavor | None = None
    control_rate_hz: float = 100.0
    attitude_rate_hz: float = 20.0
    status_rate_hz: float = 2.0
    battery_rate_hz: float = 1.0
    global_position_rate_hz: float = 5.0
    command_timeout_s: float = 1.5
    command_attempts: int = 4
    in_progress_timeout_s: float = 3.0
    wall_timeout_factor: float = 4.0
    link_timeout_s: float = 3.0
    silence_timeout_wall_s: float = 3.0
    stream_timeout_s: float = 3.0
    home_request_interval_s: float = 2.0
    ready_timeout_s: float = 120.0
    arm_timeout_s: float = 60.0
    arm_retry_interval_s: float = 1.0
    mode_timeout_s: float = 3.0
    takeoff_timeout_s: float = 90.0
    takeoff_tolerance_m: float = 0.5
    land_timeout_s: float = 300.0
    offboard_prestream_s: float = 0.3
    guided_takeoff_hold: bool = False
    signing: SigningConfig | None = None
    resume_after_link_loss: bool = True

    def __post_init__(self) -> None:
        for name in ("vehicle_sysid", "own_sysid"):
            value = getattr(self, name)
            if value is not None and not 1 <= value <= 255:
                raise LinkConfigError(f"{name} must be 1..255, got {value}")
        if not 1 <= self.own_compid <= 255:
            raise LinkConfigError(f"own_compid must be 1..255, got {self.own_compid}")
        if not 1.0 <= self.control_rate_hz <= 1000.0:
            raise LinkConfigError(f"control_rate_hz must be 1..1000, got {self.control_rate_hz}")
        if not 10.0 <= self.attitude_rate_hz <= 50.0:
            raise LinkConfigError(f"attitude_rate_hz must be 10..50, got {self.attitude_rate_hz}")
        if self.command_attempts < 1:
            raise LinkConfigError(f"command_attempts must be >= 1, got {self.command_attempts}")
        if self.wall_timeout_factor < 1.0:
            raise LinkConfigError(f"wall_timeout_factor must be >= 1, got {self.wall_timeout_factor}")
        for name in ("status_rate_hz", "battery_rate_hz", "global_position_rate_hz", "command_timeout_s",
                     "in_progress_timeout_s", "link_timeout_s", "silence_timeout_wall_s", "stream_timeout_s",
                     "home_request_interval_s", "ready_timeout_s", "arm_timeout_s", "arm_retry_interval_s",
                     "mode_timeout_s", "takeoff_timeout_s", "takeoff_tolerance_m", "land_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise LinkConfigError(f"{name} must be positive, got {value}")


FAILSAFE_GAP_S = 0.5  # vehicle seconds without telemetry that make a mode change a link-loss failsafe
FAILSAFE_DECIDE_WALL_S = 0.5  # wall seconds to wait for the telemetry that decides it
HEARTBEAT_GAP_S = 1.5  # vehicle seconds between two HEARTBEATs (1 Hz) that mean the link was silent


# -- results and events ----------------------------------------------------------------------------------------

class CommandOutcome(enum.Enum):
    """Final result of a COMMAND_LONG (MAV_RESULT, plus TIMEOUT when no ACK came)."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    CANCELLED = 6
    TIMEOUT = -1

    @classmethod
    def from_result(cls, result: int) -> CommandOutcome:
        try:
            return cls(result)
        except ValueError:
            return cls.FAILED  # a MAV_RESULT we do not know is not a success


class ActionKind(enum.Enum):
    WAIT_READY = "wait_ready"
    ARM = "arm"
    DISARM = "disarm"
    TAKEOFF = "takeoff"
    START_OFFBOARD = "start_offboard"
    SET_MODE = "set_mode"
    LAND = "land"
    RETURN_TO_LAUNCH = "return_to_launch"
    RESUME = "resume"  # started by the core itself: back to offboard after a link-loss failsafe


@dataclass(frozen=True, slots=True)
class VehicleFound:
    sysid: int
    flavor: Flavor
    autopilot: int
    mav_type: int


@dataclass(frozen=True, slots=True)
class LinkLost:
    reason: str


@dataclass(frozen=True, slots=True)
class LinkRestored:
    pass


@dataclass(frozen=True, slots=True)
class VehicleRebooted:
    time_boot_ms: int


@dataclass(frozen=True, slots=True)
class ReadyChanged:
    ready: bool


@dataclass(frozen=True, slots=True)
class NewSample:
    """A sample for the application to answer (only while it has control)."""

    sample: Sample


@dataclass(frozen=True, slots=True)
class ModeChanged:
    mode: FlightMode | None
    custom_mode: int
    armed: bool


@dataclass(frozen=True, slots=True)
class OperatorTakeover:
    """Someone else changed what the vehicle does while we were flying it; the mission layer should yield."""

    mode: FlightMode | None
    armed: bool
    reason: str


@dataclass(frozen=True, slots=True)
class FailsafeResume:
    """The link came back after a loss during which the vehicle's failsafe took it (``mode``); the core is
    re-entering the offboard mode (its `ActionFinished` of kind RESUME says how that went)."""

    mode: FlightMode | None
    reason: str


@dataclass(frozen=True, slots=True)
class ActionFinished:
    action_id: int
    kind: ActionKind
    ok: bool
    detail: str


@dataclass(frozen=True, slots=True)
class CommandFinished:
    """Result of a command sent with `LinkCore.command_long`."""

    ticket: int
    command: int
    outcome: CommandOutcome


@dataclass(frozen=True, slots=True)
class StatusText:
    severity: int
    text: str


@dataclass(frozen=True, slots=True)
class StreamUnavailable:
    msg_id: int
    outcome: CommandOutcome


LinkEvent = (VehicleFound | LinkLost | LinkRestored | VehicleRebooted | ReadyChanged | NewSample | ModeChanged
             | OperatorTakeover | FailsafeResume | ActionFinished | CommandFinished | StatusText | StreamUnavailable)


@dataclass(slots=True)
class LinkStats:
    """Counters of what the link received and sent (codec-level drops are in ``codec``)."""

    codec: CodecStats
    not_from_vehicle: int = 0  # well-formed frames from another system or component
    before_vehicle: int = 0  # frames before the vehicle's HEARTBEAT was heard
    bad_values: int = 0  # well-framed messages with values we cannot use
    acks_not_for_us: int = 0
    samples: int = 0
    app_answers: int = 0
    auto_answers: int = 0
    refresh_answers: int = 0  # last setpoint re-stamped for GLOBAL_POSITION_INT between samples
    commands_sent: int = 0
    command_retries: int = 0
    stream_requests: int = 0


# -- internal steps ------------------------------------------------------------------------------------------

@dataclass(slots=True)
class _Deadline:
    vehicle_s: float | None
    wall_s: float


@dataclass(slots=True, eq=False)
class _Command:
    ticket: int
    command: int
    params: tuple[float, float, float, float, float, float, float]
    on_done: Callable[[CommandOutcome], None] | None = None
    public: bool = False
    sends: int = 0
    deadline: _Deadline | None = None
    outcome: CommandOutcome | None = None


@dataclass(slots=True, eq=False)
class _Wait:
    cond: Callable[[], bool]
    deadline: _Deadline
    timed_out: bool = False


@dataclass(slots=True, eq=False)
class _AwaitCommand:
    command: _Command

    @property
    def outcome(self) -> CommandOutcome:
        assert self.command.outcome is not None
        return self.command.outcome


_Step = _Wait | _AwaitCommand
#: A procedure returns None on success or the reason it failed.
_Proc = Generator[_Step, None, str | None]


@dataclass(slots=True, eq=False)
class _Procedure:
    action_id: int
    kind: ActionKind
    gen: _Proc
    step: _Step | None = None


@dataclass(slots=True, eq=False)
class _Stream:
    msg_id: int
    interval_us: float
    seen: bool = False
    pending: bool = False
    denied: bool = False
    unanswered_checks: int = 0
    check: _Deadline | None = None


Params7 = tuple[float, float, float, float, float, float, float]


class LinkCore:
    """Sans-I/O state machine of the onboard computer's link to one autopilot (see the module docstring).

    Parameters
    ----------
    config:
        Link configuration.
    """

    def __init__(self, config: LinkConfig = LinkConfig()) -> None:
        self.config = config
        first_sysid = config.own_sysid or config.vehicle_sysid or 1
        self.codec = MavCodec(first_sysid, config.own_compid, config.signing)
        self.stats = LinkStats(self.codec.stats)
        self._frames: list[bytes] = []
        self._events: list[LinkEvent] = []
        # clocks
        self._wall_s = 0.0
        self._vehicle_s: float | None = None
        self._boot_ms: int | None = None
        # vehicle
        self._sysid: int | None = None
        self._flavor: Flavor | None = None
        self._connected = False
        self._ever_connected = False
        self._last_hb_vehicle_s: float | None = None
        self._last_rx_wall_s = 0.0
        self._next_hb: _Deadline | None = None
        self._armed = False
        self._custom_mode = 0
        self._base_mode = 0
        self._mode: FlightMode | None = None
        self._landed = LandedState.UNDEFINED
        self._prearm_ok = False
        self._sys_status_seen = False
        self._ready = False
        self._sample: Sample | None = None
        self._sample_interval_ms = 0
        self._sample_vehicle_s: float | None = None
        self._attitude: Attitude | None = None
        self._battery: Battery | None = None
        self._home: Home | None = None
        self._global: GlobalPosition | None = None
        # streams
        self._streams: dict[int, _Stream] = {}
        self._home_pending = False
        self._home_check: _Deadline | None = None
        # commands
        self._next_ticket = 1
        self._inflight: dict[int, _Command] = {}
        self._queued: dict[int, deque[_Command]] = {}
        # setpoints
        self._app_control = False
        self._quiet = False  # no automatic answers (ArduPilot's GUIDED takeoff)
        self._clock_held = False  # no automatic answers: the application holds a lockstep world's clock
        self._hold: PositionSetpoint | None = None
        self._last_setpoint: Setpoint | None = None
        self._last_stamp_ms = -1
        self._streak_start_s: float | None = None
        self._last_setpoint_s: float | None = None
        # actions
        self._next_action = 1
        self._proc: _Procedure | None = None
        self._expected: frozenset[FlightMode] | None = None
        self._lost_while_flying = False  # the link went while we flew: a failsafe mode change is expected
        self._last_hb_wall_s: float | None = None
        # A mode change seen while flying, waiting for the next vehicle time: (reason, vehicle time, wall time).
        self._pending_takeover: tuple[str, float | None, float] | None = None

    # =========================================================================================================
    # input
    # =========================================================================================================
    def receive_data(self, data: bytes, wall_s: float) -> None:
        """Bytes from a stream transport (TCP, serial): frames may span calls, garbage is skipped."""
        for msg in self.codec.receive_data(data):
            self.handle_message(msg, wall_s)
        self.tick(wall_s)

    def receive_datagram(self, data: bytes, wall_s: float) -> None:
        """One UDP datagram (frames never span datagrams)."""
        for msg in self.codec.receive_datagram(data):
            self.handle_message(msg, wall_s)
        self.tick(wall_s)

    def handle_message(self, msg: MAVLinkMessage, wall_s: float) -> None:
        """One decoded message (from our codec or any other source)."""
        self._wall_s = max(self._wall_s, wall_s)
        try:
            self._dispatch(msg)
        except (ValueError, TypeError, AttributeError, OverflowError, KeyError, IndexError):
            self.stats.bad_values += 1  # a well-framed message with values we cannot use: never a crash

    def tick(self, wall_s: float) -> None:
        """Let time pass: heartbeat, stream checks, command retries, deadlines. Call every ~10-20 ms."""
        self._wall_s = max(self._wall_s, wall_s)
        self._heartbeat_due()
        if self._pending_takeover is not None and self._wall_s - self._pending_takeover[2] > FAILSAFE_DECIDE_WALL_S:
            self._decide_takeover(timed_out=True)  # no telemetry after the mode change: treat it as a takeover
        if self._sysid is not None:
            self._check_link()
            self._check_streams()
            self._check_commands()
        self._update_ready()
        self._advance()

    # =========================================================================================================
    # output
    # =========================================================================================================
    def take_frames(self) -> list[bytes]:
        """Encoded frames to send, oldest first (one UDP datagram each)."""
        out, self._frames = self._frames, []
        return out

    def take_events(self) -> list[LinkEvent]:
        out, self._events = self._events, []
        return out

    def _send(self, msg: MAVLinkMessage) -> None:
        self._frames.append(self.codec.encode(msg))

    # =========================================================================================================
    # state
    # =========================================================================================================
    @property
    def sysid(self) -> int | None:
        return self._sysid

    @property
    def flavor(self) -> Flavor | None:
        return self._flavor

    @property
    def connected(self) -> bool:
        return self._connected

    @property
    def ready(self) -> bool:
        return self._ready

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def mode(self) -> FlightMode | None:
        return self._mode

    @property
    def sample(self) -> Sample | None:
        return self._sample

    @property
    def vehicle_time_s(self) -> float | None:
        return self._vehicle_s

    @property
    def has_control(self) -> bool:
        return self._app_control

    @property
    def action_running(self) -> ActionKind | None:
        return None if self._proc is None else self._proc.kind

    @property
    def monitoring(self) -> frozenset[FlightMode] | None:
        """The modes our actions lead to (None: not watching for a takeover)."""
        return self._expected

    def state(self) -> VehicleState:
        return VehicleState(
            sysid=self._sysid, flavor=self._flavor, connected=self._connected, armed=self._armed,
            mode=self._mode, custom_mode=self._custom_mode, landed_state=self._landed, ready=self._ready,
            prearm_ok=self._prearm_ok, sample=self._sample, attitude=self._attitude, battery=self._battery,
            home=self._home, global_position=self._global, vehicle_time_s=self._vehicle_s)

    # =========================================================================================================
    # time
    # =========================================================================================================
    def _observe_boot_ms(self, time_boot_ms: int) -> None:
        t = int(time_boot_ms)
        if self._boot_ms is None or self._vehicle_s is None:
            self._boot_ms = t
            self._vehicle_s = t / 1000.0
            return
        if t >= self._boot_ms:
            self._vehicle_s += (t - self._boot_ms) / 1000.0
            self._boot_ms = t
            if self._last_hb_wall_s == self._wall_s:
                # A HEARTBEAT carries no time: one that came with this telemetry (same datagram) is this recent;
                # else a HEARTBEAT ahead of the first telemetry after a silence would look 'lost' at once.
                self._last_hb_vehicle_s = self._vehicle_s
            if self._pending_takeover is not None:
                self._decide_takeover()
        elif t < self._boot_ms - _REBOOT_BACKSTEP_MS:
            self._boot_ms = t  # the vehicle rebooted: our clock stays monotonic, only its base moves
            self._on_reboot(t)
        # a slightly older stamp (reordering) does not move the clock

    def _deadline(self, duration_s: float) -> _Deadline:
        if self._vehicle_s is None:
            return _Deadline(None, self._wall_s + duration_s)
        return _Deadline(self._vehicle_s + duration_s, self._wall_s + duration_s * self.config.wall_timeout_factor)

    def _expired(self, d: _Deadline) -> bool:
        if d.vehicle_s is None and self._vehicle_s is not None:
            # Made before the vehicle clock was known: from now on the rest of it runs on vehicle time.
            remaining = max(0.0, d.wall_s - self._wall_s)
            d.vehicle_s = self._vehicle_s + remaining
            d.wall_s = self._wall_s + remaining * self.config.wall_timeout_factor
        if d.vehicle_s is not None and self._vehicle_s is not None and self._vehicle_s >= d.vehicle_s - 1e-9:
            return True
        return self._wall_s >= d.wall_s

    # =========================================================================================================
    # receiving
    # =========================================================================================================
    def _dispatch(self, msg: MAVLinkMessage) -> None:
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        mid = msg.get_msgId()
        if self._sysid is None:
            if mid == MSG_HEARTBEAT and self._is_autopilot_heartbeat(msg, src_sys, src_comp):
                self._found(msg, src_sys)
            else:
                self.stats.before_vehicle += 1
                return
        if src_sys != self._sysid or src_comp != MAV_COMP_ID_AUTOPILOT1:
            self.stats.not_from_vehicle += 1
            return
        self._last_rx_wall_s = self._wall_s
        handler = _HANDLERS.get(mid)
        if handler is not None:
            handler(self, msg)

    def _is_autopilot_heartbeat(self, msg: MAVLinkMessage, src_sys: int, src_comp: int) -> bool:
        if src_comp != MAV_COMP_ID_AUTOPILOT1 or src_sys == 0:
            return False
        if self.config.vehicle_sysid is not None and src_sys != self.config.vehicle_sysid:
            return False
        return bool(msg.autopilot != MAV_AUTOPILOT_INVALID and msg.type not in (MAV_TYPE_GCS,
                                                                             MAV_TYPE_ONBOARD_CONTROLLER))

    def _found(self, msg: MAVLinkMessage, sysid: int) -> None:
        flavor = self.config.flavor or Flavor.from_autopilot(msg.autopilot) or Flavor.PX4
        self._sysid = sysid
        self._flavor = flavor
        if self.config.own_sysid is None:
            self.codec.mav.srcSystem = sysid
        self._events.append(VehicleFound(sysid, flavor, int(msg.autopilot), int(msg.type)))
        self._next_hb = None  # announce ourselves with the new ids now
        self._start_streams()

    def _own_sysid(self) -> int:
        return int(self.codec.mav.srcSystem)

    # -- per message ---------------------------------------------------------------------------------------
    def _on_heartbeat(self, m: MAVLinkMessage) -> None:
        prev_hb = self._last_hb_vehicle_s
        if prev_hb is not None and self._vehicle_s is not None and self._vehicle_s - prev_hb > HEARTBEAT_GAP_S:
            self._lost_while_flying = self._lost_while_flying or (self._expected is not None and self._armed)
        self._last_hb_vehicle_s = self._vehicle_s
        self._last_hb_wall_s = self._wall_s
        if not self._connected:
            self._connected = True
            if self._ever_connected:
                self._events.append(LinkRestored())
            self._ever_connected = True
        base_mode, custom_mode = int(m.base_mode), int(m.custom_mode)
        armed = bool(base_mode & MODE_FLAG_SAFETY_ARMED)
        assert self._flavor is not None
        mode = flavors.decode_mode(self._flavor, custom_mode) if base_mode & MODE_FLAG_CUSTOM_MODE_ENABLED else None
        changed = custom_mode != self._custom_mode or armed != self._armed or mode is not self._mode
        was_armed = self._armed
        self._base_mode, self._custom_mode, self._armed, self._mode = base_mode, custom_mode, armed, mode
        if changed:
            self._events.append(ModeChanged(mode, custom_mode, armed))
        self._check_takeover(was_armed)
        self._lost_while_flying = False  # only the first HEARTBEAT after a loss tells what the failsafe did

    def _on_sys_status(self, m: MAVLinkMessage) -> None:
        present = int(m.onboard_control_sensors_present)
        health = int(m.onboard_control_sensors_health)
        self._sys_status_seen = True
        self._prearm_ok = bool(health & SYS_STATUS_PREARM_CHECK) if present & SYS_STATUS_PREARM_CHECK else True
        if self._battery is None or self._battery.current_a is None:
            voltage = m.voltage_battery / 1000.0 if m.voltage_battery != 0xFFFF else math.nan
            current = m.current_battery / 100.0 if m.current_battery >= 0 else None
            soc = m.battery_remaining / 100.0 if 0 <= m.battery_remaining <= 100 else None
            self._battery = Battery(voltage, current, soc)
        self._seen(MSG_SYS_STATUS)

    def _on_battery_status(self, m: MAVLinkMessage) -> None:
        cells = [v for v in m.voltages if v != 0xFFFF]
        voltage = sum(cells) / 1000.0 if cells else math.nan
        current = m.current_battery / 100.0 if m.current_battery >= 0 else None
        soc = m.battery_remaining / 100.0 if 0 <= m.battery_remaining <= 100 else None
        self._battery = Battery(voltage, current, soc)
        self._seen(MSG_BATTERY_STATUS)

    def _on_extended_sys_state(self, m: MAVLinkMessage) -> None:
        try:
            self._landed = LandedState(int(m.landed_state))
        except ValueError:
            self._landed = LandedState.UNDEFINED
        self._seen(MSG_EXTENDED_SYS_STATE)

    def _on_attitude(self, m: MAVLinkMessage) -> None:
        self._observe_boot_ms(m.time_boot_ms)
        if not all(math.isfinite(v) for v in (m.roll, m.pitch, m.yaw)):
            self.stats.bad_values += 1
            return
        roll, pitch, yaw = frames.euler_ned_to_enu(m.roll, m.pitch, m.yaw)
        self._attitude = Attitude(int(m.time_boot_ms), roll, pitch, yaw)
        self._seen(MSG_ATTITUDE)

    def _on_timestamped(self, m: MAVLinkMessage) -> None:
        self._observe_boot_ms(m.time_boot_ms)

    def _on_local_position(self, m: MAVLinkMessage) -> None:
        self._observe_boot_ms(m.time_boot_ms)
        values = (m.x, m.y, m.z, m.vx, m.vy, m.vz)
        if not all(math.isfinite(v) for v in values):
            self.stats.bad_values += 1
            return
        yaw = self._attitude.yaw_rad if self._attitude is not None else math.nan
        sample = Sample(int(m.time_boot_ms), frames.ned_to_enu((m.x, m.y, m.z)),
                        frames.ned_to_enu((m.vx, m.vy, m.vz)), yaw)
        if self._sample is not None and sample.time_boot_ms > self._sample.time_boot_ms:
            self._sample_interval_ms = sample.time_boot_ms - self._sample.time_boot_ms
        self._sample = sample
        self._sample_vehicle_s = self._vehicle_s
        self.stats.samples += 1
        self._seen(MSG_LOCAL_POSITION_NED)
        if self._app_control:
            self._events.append(NewSample(sample))
        elif not (self._quiet or self._clock_held):
            self._send_setpoint(sample.time_boot_ms, self._hold_setpoint(sample))
            self.stats.auto_answers += 1

    def _on_global_position(self, m: MAVLinkMessage) -> None:
        self._observe_boot_ms(m.time_boot_ms)
        t = int(m.time_boot_ms)
        self._global = GlobalPosition(t, frames.e7_to_deg(m.lat), frames.e7_to_deg(m.lon), m.alt / 1000.0,
                                      m.relative_alt / 1000.0)
        self._seen(MSG_GLOBAL_POSITION_INT)
        # A lockstep world waits for an answer to its newest *position* telemetry, GLOBAL_POSITION_INT included.
        # One that falls strictly between two samples (a control rate below the world's tick rate) will get no
        # sample of its own: re-stamp the last setpoint (a zero-order hold) rather than stall the world. One at a
        # sample's time is left to that sample's answer. The rule looks only at stamps, never at how the bytes
        # were batched, so a lockstep run stays deterministic.
        if (self._sample is None or self._last_setpoint is None or self._sample_interval_ms <= 0 or self._quiet
                or (self._clock_held and not self._app_control)):
            return
        latest = self._sample.time_boot_ms
        if latest < t < latest + self._sample_interval_ms and t > self._last_stamp_ms:
            self._send_setpoint(t, self._last_setpoint)
            self.stats.refresh_answers += 1

    def _on_home_position(self, m: MAVLinkMessage) -> None:
        if not all(math.isfinite(v) for v in (m.x, m.y, m.z)):
            self.stats.bad_values += 1
            return
        self._home = Home(frames.ned_to_enu((m.x, m.y, m.z)), frames.e7_to_deg(m.latitude),
                          frames.e7_to_deg(m.longitude), m.altitude / 1000.0)

    def _on_statustext(self, m: MAVLinkMessage) -> None:
        text = m.text
        if isinstance(text, bytes):
            text = text.decode("utf-8", errors="replace")
        self._events.append(StatusText(int(m.severity), str(text).rstrip("\x00")))

    def _on_command_ack(self, m: MAVLinkMessage) -> None:
        cmd = self._inflight.get(int(m.command))
        ts = getattr(m, "target_system", 0)
        tc = getattr(m, "target_component", 0)
        if ts not in (0, self._own_sysid()) or tc not in (0, self.config.own_compid):
            self.stats.acks_not_for_us += 1  # e.g. the answer to a GCS on the same link
            return
        if cmd is None:
            return  # a late duplicate
        if int(m.result) == MAV_RESULT_IN_PROGRESS:
            cmd.deadline = self._deadline(self.config.in_progress_timeout_s)
            return
        self._finish_command(cmd, CommandOutcome.from_result(int(m.result)))

    def _on_reboot(self, time_boot_ms: int) -> None:
        self._events.append(VehicleRebooted(time_boot_ms))
        self._home = None
        self._start_streams()

    # =========================================================================================================
    # heartbeat, link, readiness
    # =========================================================================================================
    def _heartbeat_due(self) -> None:
        d = self._next_hb
        if d is not None and not self._expired(d):
            return
        self._send(self.codec.mav.heartbeat_encode(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0,
                                                   MAV_STATE_ACTIVE, 3))
        # 1 Hz of vehicle time, and at least 1 Hz of wall time (a lockstep world may be waiting for us).
        self._next_hb = _Deadline(None if self._vehicle_s is None else self._vehicle_s + 1.0, self._wall_s + 1.0)

    def goodbye(self) -> None:
        """Queue a last HEARTBEAT with MAV_STATE_POWEROFF: this companion stops now. A lockstep simulator
        stops waiting for our answers at once instead of after its grace period; an autopilot ignores it."""
        self._send(self.codec.mav.heartbeat_encode(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0,
                                                   MAV_STATE_POWEROFF, 3))

    def _check_link(self) -> None:
        if not self._connected:
            return
        reason = None
        if (self._vehicle_s is not None and self._last_hb_vehicle_s is not None
                and self._vehicle_s - self._last_hb_vehicle_s > self.config.link_timeout_s):
            reason = f"no HEARTBEAT for {self.config.link_timeout_s:g} s of vehicle time"
        elif self._wall_s - self._last_rx_wall_s > self.config.silence_timeout_wall_s:
            reason = f"nothing received for {self.config.silence_timeout_wall_s:g} s"
        if reason is None:
            return
        self._connected = False
        # Flying on our setpoints when it went: a mode change seen when it is back is the failsafe's doing.
        self._lost_while_flying = self._expected is not None and self._armed and self._proc is None
        self._events.append(LinkLost(reason))
        # Waiting for readiness goes on across a drop (ready needs the link; its own deadline bounds it): a lockstep
        # world that waits its grace for one slow starter silences every other drone for that long at start-up.
        if self._proc is not None and self._proc.kind is not ActionKind.WAIT_READY:
            self._cancel_action(f"link lost: {reason}")

    def _sample_fresh(self) -> bool:
        return (self._sample_vehicle_s is not None and self._vehicle_s is not None
                and self._vehicle_s - self._sample_vehicle_s <= 1.0)

    def _update_ready(self) -> None:
        ready = (self._connected and self._sys_status_seen and self._prearm_ok and self._sample_fresh()
                 and self._home is not None)
        if ready != self._ready:
            self._ready = ready
            self._events.append(ReadyChanged(ready))

    # =========================================================================================================
    # streams
    # =========================================================================================================
    def _start_streams(self) -> None:
        c = self.config
        rates = {MSG_LOCAL_POSITION_NED: c.control_rate_hz, MSG_ATTITUDE: c.attitude_rate_hz,
                 MSG_SYS_STATUS: c.status_rate_hz, MSG_EXTENDED_SYS_STATE: c.status_rate_hz,
                 MSG_BATTERY_STATUS: c.battery_rate_hz, MSG_GLOBAL_POSITION_INT: c.global_position_rate_hz}
        self._streams = {mid: _Stream(mid, 1e6 / hz) for mid, hz in rates.items()}
        for s in self._streams.values():
            self._request_stream(s)
        self._home_check = None

    def _request_stream(self, s: _Stream) -> None:
        s.pending = True
        s.seen = False
        s.check = self._deadline(self.config.stream_timeout_s * min(2 ** max(0, s.unanswered_checks - 2), 10))
        self.stats.stream_requests += 1

        def done(outcome: CommandOutcome, s: _Stream = s) -> None:
            s.pending = False
            if outcome in (CommandOutcome.DENIED, CommandOutcome.UNSUPPORTED):
                s.denied = True
                self._events.append(StreamUnavailable(s.msg_id, outcome))

        self._command(CMD_SET_MESSAGE_INTERVAL, (float(s.msg_id), float(round(s.interval_us)), 0.0, 0.0, 0.0, 0.0,
                                                 0.0), done)

    def _seen(self, mid: int) -> None:
        s = self._streams.get(mid)
        if s is not None:
            s.seen = True

    def _check_streams(self) -> None:
        for s in self._streams.values():
            if s.denied or s.pending or s.check is None or not self._expired(s.check):
                continue
            if s.seen:
                s.seen = False
                s.unanswered_checks = 0
                s.check = self._deadline(self.config.stream_timeout_s)
            else:
                s.unanswered_checks += 1
                self._request_stream(s)  # it did not start (ArduPilot before its EKF is ready) or it stopped
        if self._home is None and not self._home_pending and (self._home_check is None
                                                               or self._expired(self._home_check)):
            self._home_pending = True
            self._home_check = self._deadline(self.config.home_request_interval_s)

            def done(outcome: CommandOutcome) -> None:
                self._home_pending = False

            self._command(CMD_REQUEST_MESSAGE, (float(MSG_HOME_POSITION), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), done)

    # =========================================================================================================
    # commands
    # =========================================================================================================
    def command_long(self, command: int, params: Params7) -> int:
        """Send any COMMAND_LONG with our retry policy; its result comes as `CommandFinished` (same ticket)."""
        if self._sysid is None:
            raise LocalProtocolError("no vehicle yet: wait for VehicleFound before sending commands")
        return self._command(command, params, public=True).ticket

    def _command(self, command: int, params: Params7, on_done: Callable[[CommandOutcome], None] | None = None,
                 public: bool = False) -> _Command:
        cmd = _Command(self._next_ticket, command, params, on_done, public)
        self._next_ticket += 1
        if command in self._inflight:
            self._queued.setdefault(command, deque()).append(cmd)
        else:
            self._inflight[command] = cmd
            self._transmit(cmd)
        return cmd

    def _transmit(self, cmd: _Command) -> None:
        assert self._sysid is not None
        if cmd.sends:
            self.stats.command_retries += 1
        confirmation = min(cmd.sends, 255)
        self._send(self.codec.mav.command_long_encode(self._sysid, MAV_COMP_ID_AUTOPILOT1, cmd.command,
                                                      confirmation, *cmd.params))
        cmd.sends += 1
        cmd.deadline = self._deadline(self.config.command_timeout_s)
        self.stats.commands_sent += 1

    def _check_commands(self) -> None:
        for cmd in list(self._inflight.values()):
            if cmd.deadline is None or not self._expired(cmd.deadline):
                continue
            if cmd.sends < self.config.command_attempts:
                self._transmit(cmd)
            else:
                self._finish_command(cmd, CommandOutcome.TIMEOUT)

    def _finish_command(self, cmd: _Command, outcome: CommandOutcome) -> None:
        if self._inflight.get(cmd.command) is cmd:
            del self._inflight[cmd.command]
        cmd.outcome = outcome
        if cmd.on_done is not None:
            cmd.on_done(outcome)
        if cmd.public:
            self._events.append(CommandFinished(cmd.ticket, cmd.command, outcome))
        queue = self._queued.get(cmd.command)
        if queue and cmd.command not in self._inflight:
            nxt = queue.popleft()
            self._inflight[nxt.command] = nxt
            self._transmit(nxt)

    def _unset(self) -> float:
        """An unused command parameter: NaN for PX4 (and generic), 0 for ArduPilot (what MAVSDK sends)."""
        return 0.0 if self._flavor is Flavor.ARDUPILOT else math.nan

    # =========================================================================================================
    # setpoints
    # =========================================================================================================
    def hold_clock(self, held: bool) -> None:
        """While held, samples nobody answers stay unanswered, so a lockstep world waits (up to its grace)
        instead of running vehicle time through a wall-time wait of ours (opening zenoh, forming the fleet).
        Ending the hold answers the newest sample at once. Harmless on the ground against a real autopilot:
        it only pauses the setpoint stream the link keeps up by itself."""
        self._clock_held = held
        self._answer_unanswered()

    def take_control(self) -> None:
        """From the next sample on, the application answers every sample (`NewSample` -> `answer`)."""
        self._app_control = True

    def release_control(self, hold: PositionSetpoint | None = None) -> None:
        """Back to automatic answers: hold ``hold`` (default: where the vehicle is now, at its heading)."""
        self._app_control = False
        s = self._sample
        if hold is not None:
            self._hold = hold
        elif s is not None:
            self._hold = PositionSetpoint(s.pos_enu_m, s.yaw_rad if math.isfinite(s.yaw_rad) else None)
        self._answer_unanswered()

    def _answer_unanswered(self) -> None:
        """Answer the newest sample with the hold if nobody has, when automatic answers are on again."""
        s = self._sample
        if (s is not None and s.time_boot_ms > self._last_stamp_ms
                and not (self._app_control or self._quiet or self._clock_held)):
            self._send_setpoint(s.time_boot_ms, self._hold_setpoint(s))
            self.stats.auto_answers += 1

    def answer(self, sample: Sample, setpoint: Setpoint) -> None:
        """Send ``setpoint`` stamped with ``sample.time_boot_ms`` (the sample it was computed from).

        Raises
        ------
        LocalProtocolError
            Before the vehicle is known.
        ValueError
            For a setpoint with non-finite values.
        """
        if self._sysid is None:
            raise LocalProtocolError("no vehicle yet: nothing to answer")
        values = _setpoint_values(setpoint)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"setpoint with non-finite values: {setpoint}")
        self._send_setpoint(sample.time_boot_ms, setpoint)
        self.stats.app_answers += 1

    def _hold_setpoint(self, sample: Sample) -> PositionSetpoint:
        if self._hold is not None:
            return self._hold
        # No explicit hold: "stay where you are" (harmless whatever mode the vehicle is in).
        return PositionSetpoint(sample.pos_enu_m, None)

    def _send_setpoint(self, stamp_ms: int, sp: Setpoint) -> None:
        assert self._sysid is not None
        pos = vel = acc = (0.0, 0.0, 0.0)
        if isinstance(sp, AccelerationSetpoint):
            acc, mask = frames.enu_to_ned(sp.acc_enu_m_s2), MASK_ACCELERATION_YAW
        elif isinstance(sp, VelocitySetpoint):
            vel, mask = frames.enu_to_ned(sp.vel_enu_m_s), MASK_VELOCITY_YAW
        else:
            pos, mask = frames.enu_to_ned(sp.pos_enu_m), MASK_POSITION_YAW
        yaw_ned = 0.0
        if sp.yaw_rad is None or not math.isfinite(sp.yaw_rad):
            mask |= _IGNORE_YAW
        else:
            yaw_ned = frames.euler_enu_to_ned(0.0, 0.0, sp.yaw_rad)[2]
        self._send(self.codec.mav.set_position_target_local_ned_encode(
            stamp_ms, self._sysid, MAV_COMP_ID_AUTOPILOT1, MAV_FRAME_LOCAL_NED, mask, *pos, *vel, *acc, yaw_ned, 0.0))
        self._last_setpoint = sp
        self._last_stamp_ms = max(self._last_stamp_ms, stamp_ms)
        now = self._vehicle_s
        if now is not None:
            if self._last_setpoint_s is None or self._streak_start_s is None or now - self._last_setpoint_s > 0.5:
                self._streak_start_s = now
            self._last_setpoint_s = now

    def _streaming_for(self, duration_s: float) -> bool:
        """Setpoints have gone out without a gap for ``duration_s`` (PX4 wants a stream before OFFBOARD)."""
        now = self._vehicle_s
        return (now is not None and self._streak_start_s is not None and self._last_setpoint_s is not None
                and now - self._last_setpoint_s <= 0.5 and now - self._streak_start_s >= duration_s)

    # =========================================================================================================
    # actions
    # =========================================================================================================
    def wait_ready(self) -> int:
        """Finish when the vehicle is armable (pre-arm healthy, position flowing, home known)."""
        return self._start(ActionKind.WAIT_READY, self._proc_wait_ready())

    def arm(self) -> int:
        """Arm, retrying while the vehicle is not ready yet (ArduPilot: select GUIDED first)."""
        return self._start(ActionKind.ARM, self._proc_arm())

    def disarm(self) -> int:
        return self._start(ActionKind.DISARM, self._proc_disarm())

    def takeoff(self, alt_rel_m: float) -> int:
        """Take off to ``alt_rel_m`` above home and finish when the altitude is reached."""
        if not (math.isfinite(alt_rel_m) and alt_rel_m > 0):
            raise ValueError(f"takeoff altitude must be positive, got {alt_rel_m}")
        return self._start(ActionKind.TAKEOFF, self._proc_takeoff(alt_rel_m))

    def start_offboard(self) -> int:
        """Enter the mode in which our setpoints fly the vehicle: PX4 OFFBOARD, ArduPilot GUIDED."""
        return self._start(ActionKind.START_OFFBOARD, self._proc_offboard())

    def set_mode(self, mode: FlightMode) -> int:
        """Any mode the flavour has (e.g. HOLD); the HEARTBEAT must confirm it."""
        return self._start(ActionKind.SET_MODE, self._proc_mode_action(mode))

    def land(self, wait_disarmed: bool = False) -> int:
        """Land here; finish on the ground (and, if asked, once the vehicle has disarmed itself)."""
        return self._start(ActionKind.LAND, self._proc_land(wait_disarmed))

    def return_to_launch(self, wait_landed: bool = True) -> int:
        """Return home and land (finish on the ground, or as soon as the vehicle is in RTL)."""
        return self._start(ActionKind.RETURN_TO_LAUNCH, self._proc_rtl(wait_landed))

    def cancel_action(self) -> None:
        self._cancel_action("cancelled")

    def _start(self, kind: ActionKind, gen: _Proc) -> int:
        self._cancel_action(f"superseded by {kind.value}")
        aid = self._next_action
        self._next_action += 1
        self._proc = _Procedure(aid, kind, gen)
        self._advance()
        return aid

    def _cancel_action(self, why: str) -> None:
        p = self._proc
        if p is None:
            return
        self._proc = None
        p.gen.close()  # runs the procedure's `finally` (e.g. ends a quiet window)
        self._events.append(ActionFinished(p.action_id, p.kind, False, why))
        if p.kind is ActionKind.RESUME and not why.startswith(("superseded", "operator took over")):
            self._takeover(f"could not resume after a link-loss failsafe: {why}")

    def _advance(self) -> None:
        p = self._proc
        while p is not None and self._proc is p:
            if p.step is not None and not self._step_done(p.step):
                return
            try:
                p.step = next(p.gen)
            except StopIteration as stop:
                self._proc = None
                failure = stop.value
                self._events.append(ActionFinished(p.action_id, p.kind, failure is None, failure or "ok"))
                if failure is not None and p.kind is ActionKind.RESUME:
                    self._takeover(f"could not resume after a link-loss failsafe: {failure}")
                return

    def _step_done(self, step: _Step) -> bool:
        if isinstance(step, _AwaitCommand):
            return step.command.outcome is not None
        if step.cond():
            return True
        if self._expired(step.deadline):
            step.timed_out = True
            return True
        return False

    # -- helpers for procedures -------------------------------------------------------------------------------
    def _wait(self, cond: Callable[[], bool], duration_s: float) -> _Wait:
        return _Wait(cond, self._deadline(duration_s))

    def _sleep(self, duration_s: float) -> _Wait:
        return _Wait(lambda: False, self._deadline(duration_s))

    def _cmd(self, command: int, params: Params7) -> _AwaitCommand:
        return _AwaitCommand(self._command(command, params))

    def _monitor(self, *modes: FlightMode) -> None:
        self._expected = frozenset(modes)

    def _monitor_also(self, *modes: FlightMode) -> None:
        """Allow the current mode too while a mode change we asked for is on its way."""
        current = () if self._mode is None else (self._mode,)
        self._expected = frozenset((*modes, *current, *(self._expected or ())))

    def _check_takeover(self, was_armed: bool) -> None:
        expected = self._expected
        if expected is None:
            return
        if was_armed and not self._armed:
            self._expected = None
            landing = FlightMode.LAND in expected or FlightMode.RTL in expected
            if self._landed is LandedState.ON_GROUND or landing:
                return  # landed and disarmed: what we asked for
            self._takeover("disarmed by someone else")
        elif self._armed and self._mode not in expected:
            self._expected = None
            name = self._mode.value if self._mode is not None else f"custom_mode {self._custom_mode:#x}"
            reason = f"mode changed to {name}"
            if self.config.resume_after_link_loss and self._proc is None:
                if self._lost_while_flying:
                    self._resume(reason)
                else:
                    # Was the link silent meanwhile? The next vehicle time tells (a HEARTBEAT carries none).
                    self._pending_takeover = (reason, self._vehicle_s, self._wall_s)
                return
            self._takeover(reason)

    def _decide_takeover(self, timed_out: bool = False) -> None:
        """A failsafe while the link was silent (the vehicle clock jumped) -> resume; else a takeover."""
        assert self._pending_takeover is not None
        reason, t0, _ = self._pending_takeover
        self._pending_takeover = None
        gap = None if t0 is None or self._vehicle_s is None else self._vehicle_s - t0
        if not timed_out and gap is not None and gap > FAILSAFE_GAP_S and self._armed:
            self._resume(reason)
        else:
            self._takeover(reason)

    def _resume(self, reason: str) -> None:
        self._lost_while_flying = False
        self._events.append(FailsafeResume(self._mode, f"failsafe during link loss: {reason}"))
        self._start(ActionKind.RESUME, self._proc_offboard())

    def _takeover(self, reason: str) -> None:
        self._events.append(OperatorTakeover(self._mode, self._armed, reason))
        self._hold = None
        self._cancel_action(f"operator took over: {reason}")

    def _mode_params(self, mode: FlightMode) -> Params7:
        assert self._flavor is not None
        custom = flavors.encode_mode(self._flavor, mode)
        if self._flavor is Flavor.PX4:
            base = MODE_FLAG_CUSTOM_MODE_ENABLED | (MODE_FLAG_SAFETY_ARMED if self._armed else 0)
            nan = math.nan
            return (float(base), float((custom >> 16) & 0xFF), float((custom >> 24) & 0xFF), nan, nan, nan, nan)
        return (float(MODE_FLAG_CUSTOM_MODE_ENABLED), float(custom), 0.0, 0.0, 0.0, 0.0, 0.0)

    # -- procedures -------------------------------------------------------------------------------------------
    def _proc_wait_ready(self) -> _Proc:
        w = self._wait(lambda: self._ready, self.config.ready_timeout_s)
        yield w
        if w.timed_out:
            return self._not_ready_reason()
        return None

    def _not_ready_reason(self) -> str:
        if self._sysid is None:
            return "no vehicle heard"
        missing = [name for name, ok in (("pre-arm checks", self._prearm_ok and self._sys_status_seen),
                                         ("position estimate", self._sample_fresh()),
                                         ("home position", self._home is not None)) if not ok]
        return "vehicle not ready: no " + ", no ".join(missing) if missing else "vehicle not ready"

    def _proc_set_mode(self, mode: FlightMode) -> _Proc:
        if self._mode is mode:
            return None
        if self._expected is not None:
            self._monitor_also(mode)
        for _ in range(3):
            c = self._cmd(CMD_DO_SET_MODE, self._mode_params(mode))
            yield c
            if c.outcome is CommandOutcome.TEMPORARILY_REJECTED:
                yield self._sleep(0.5)
                continue
            if c.outcome is not CommandOutcome.ACCEPTED:
                return f"mode {mode.value}: {c.outcome.name}"
            w = self._wait(lambda: self._mode is mode, self.config.mode_timeout_s)
            yield w
            if not w.timed_out:
                return None
        return f"mode {mode.value}: not confirmed by the HEARTBEAT"

    def _proc_mode_action(self, mode: FlightMode) -> _Proc:
        if self._sysid is None:
            return "no vehicle"
        failure = yield from self._proc_set_mode(mode)  # widens what we watch for while it changes
        if failure is None and self._expected is not None:
            self._monitor(mode)
        return failure

    def _proc_arm(self) -> _Proc:
        if self._sysid is None:
            return "no vehicle"
        if self._armed:
            return None
        if self._flavor is Flavor.ARDUPILOT and self._mode is not FlightMode.OFFBOARD:
            failure = yield from self._proc_set_mode(FlightMode.OFFBOARD)  # GUIDED: takeoff needs it
            if failure is not None:
                return failure
        deadline = self._deadline(self.config.arm_timeout_s)
        rejected_while_ready = 0
        last = "no answer"
        while not self._armed:
            if self._expired(deadline):
                return f"arming: {last} for {self.config.arm_timeout_s:g} s"
            u = self._unset()
            c = self._cmd(CMD_ARM_DISARM, (1.0, 0.0, u, u, u, u, u))
            yield c
            last = c.outcome.name
            if c.outcome is CommandOutcome.ACCEPTED:
                w = self._wait(lambda: self._armed, self.config.mode_timeout_s)
                yield w
            elif c.outcome in (CommandOutcome.TEMPORARILY_REJECTED, CommandOutcome.FAILED):
                if self._ready:
                    rejected_while_ready += 1
                    if rejected_while_ready > 3:
                        return f"arming {c.outcome.name} although the vehicle reports ready"
                yield self._sleep(self.config.arm_retry_interval_s)
            else:
                return f"arming: {c.outcome.name}"
        return None

    def _proc_disarm(self) -> _Proc:
        if self._sysid is None:
            return "no vehicle"
        self._expected = None
        u = self._unset()
        while self._armed:
            c = self._cmd(CMD_ARM_DISARM, (0.0, 0.0, u, u, u, u, u))
            yield c
            if c.outcome is not CommandOutcome.ACCEPTED:
                return f"disarming: {c.outcome.name}"
            w = self._wait(lambda: not self._armed, self.config.mode_timeout_s)
            yield w
            if w.timed_out:
                return "disarming: not confirmed by the HEARTBEAT"
        return None

    def _proc_takeoff(self, alt_rel_m: float) -> _Proc:
        if self._sysid is None:
            return "no vehicle"
        if not self._armed:
            return "takeoff: not armed"
        s = self._sample
        if s is None:
            return "takeoff: no position estimate"
        home = self._home
        if self._flavor is Flavor.PX4 and home is None:
            return "takeoff: home position unknown (PX4's takeoff altitude is AMSL)"
        base_z = home.pos_enu_m[2] if home is not None else s.pos_enu_m[2]
        target = (s.pos_enu_m[0], s.pos_enu_m[1], base_z + alt_rel_m)
        yaw = s.yaw_rad if math.isfinite(s.yaw_rad) else None
        # Samples are answered with a hold at the takeoff target: PX4 ignores it in AUTO.TAKEOFF, and it is
        # where the vehicle will be held afterwards. ArduPilot climbs *in GUIDED*, where any setpoint replaces
        # the takeoff, so by default the link is quiet until the altitude is reached (see guided_takeoff_hold).
        self._hold = PositionSetpoint(target, yaw)
        if self._flavor is Flavor.ARDUPILOT:
            self._monitor_also(FlightMode.OFFBOARD)
            failure = yield from self._proc_set_mode(FlightMode.OFFBOARD)
            if failure is not None:
                return failure
            self._monitor(FlightMode.OFFBOARD)
            self._quiet = not self.config.guided_takeoff_hold
            try:
                return (yield from self._takeoff_climb(
                    self._cmd(CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, alt_rel_m)), target[2], alt_rel_m))
            finally:
                self._quiet = False
        assert home is not None
        self._monitor_also(FlightMode.TAKEOFF, FlightMode.HOLD)
        nan = math.nan
        c = self._cmd(CMD_NAV_TAKEOFF, (nan, nan, nan, nan, nan, nan, home.alt_amsl_m + alt_rel_m))
        return (yield from self._takeoff_climb(c, target[2], alt_rel_m))

    def _takeoff_climb(self, c: _AwaitCommand, target_up_m: float, alt_rel_m: float) -> _Proc:
        yield c
        if c.outcome is not CommandOutcome.ACCEPTED:
            return f"takeoff: {c.outcome.name}"
        tol = self.config.takeoff_tolerance_m

        def reached() -> bool:
            now = self._sample
            return now is not None and now.pos_enu_m[2] >= target_up_m - tol

        w = self._wait(reached, self.config.takeoff_timeout_s)
        yield w
        if w.timed_out:
            return f"takeoff: {alt_rel_m:g} m not reached in {self.config.takeoff_timeout_s:g} s"
        return None

    def _proc_offboard(self) -> _Proc:
        if self._sysid is None:
            return "no vehicle"
        if not self._armed:
            return "offboard: not armed"
        if self._flavor is Flavor.PX4:
            # PX4 accepts OFFBOARD only while setpoints stream (COM_OF_LOSS_T); ours always do.
            w = self._wait(lambda: self._streaming_for(self.config.offboard_prestream_s),
                           self.config.offboard_prestream_s + self.config.mode_timeout_s)
            yield w
            if w.timed_out:
                return "offboard: no setpoint stream (no position samples?)"
        self._monitor_also(FlightMode.OFFBOARD)
        failure = yield from self._proc_set_mode(FlightMode.OFFBOARD)
        if failure is not None:
            return failure
        self._monitor(FlightMode.OFFBOARD)
        return None

    def _wait_on_ground(self, wait_disarmed: bool, what: str) -> _Proc:
        def down() -> bool:
            if wait_disarmed:
                return not self._armed
            return self._landed is LandedState.ON_GROUND or not self._armed

        w = self._wait(down, self.config.land_timeout_s)
        yield w
        if w.timed_out:
            return f"{what}: not on the ground after {self.config.land_timeout_s:g} s"
        self._hold = None
        return None

    def _proc_land(self, wait_disarmed: bool) -> _Proc:
        if self._sysid is None:
            return "no vehicle"
        self._monitor_also(FlightMode.LAND)
        u = self._unset()
        c = self._cmd(CMD_NAV_LAND, (u, u, u, math.nan, u, u, u))
        yield c
        if c.outcome is not CommandOutcome.ACCEPTED:
            return f"land: {c.outcome.name}"
        w = self._wait(lambda: self._mode is FlightMode.LAND or not self._armed, self.config.mode_timeout_s)
        yield w
        if self._armed:
            self._monitor(FlightMode.LAND)
        return (yield from self._wait_on_ground(wait_disarmed, "land"))

    def _proc_rtl(self, wait_landed: bool) -> _Proc:
        if self._sysid is None:
            return "no vehicle"
        self._monitor_also(FlightMode.RTL, FlightMode.LAND)
        u = self._unset()
        c = self._cmd(CMD_NAV_RETURN_TO_LAUNCH, (u, u, u, u, u, u, u))
        yield c
        if c.outcome is not CommandOutcome.ACCEPTED:
            return f"return to launch: {c.outcome.name}"
        w = self._wait(lambda: self._mode is FlightMode.RTL or not self._armed, self.config.mode_timeout_s)
        yield w
        if self._armed:
            self._monitor(FlightMode.RTL, FlightMode.LAND)
        if not wait_landed:
            return None if not w.timed_out else "return to launch: not confirmed by the HEARTBEAT"
        return (yield from self._wait_on_ground(False, "return to launch"))


def _setpoint_values(sp: Setpoint) -> tuple[float, ...]:
    if isinstance(sp, AccelerationSetpoint):
        return sp.acc_enu_m_s2
    if isinstance(sp, VelocitySetpoint):
        return sp.vel_enu_m_s
    return sp.pos_enu_m


_HANDLERS: dict[int, Callable[[LinkCore, MAVLinkMessage], None]] = {
    MSG_HEARTBEAT: LinkCore._on_heartbeat,
    MSG_SYS_STATUS: LinkCore._on_sys_status,
    MSG_SYSTEM_TIME: LinkCore._on_timestamped,
    MSG_ATTITUDE: LinkCore._on_attitude,
    MSG_ATTITUDE_QUATERNION: LinkCore._on_timestamped,
    MSG_LOCAL_POSITION_NED: LinkCore._on_local_position,
    MSG_GLOBAL_POSITION_INT: LinkCore._on_global_position,
    MSG_BATTERY_STATUS: LinkCore._on_battery_status,
    MSG_HOME_POSITION: LinkCore._on_home_position,
    MSG_EXTENDED_SYS_STATE: LinkCore._on_extended_sys_state,
    77: LinkCore._on_command_ack,  # COMMAND_ACK
    253: LinkCore._on_statustext,  # STATUSTEXT
}
