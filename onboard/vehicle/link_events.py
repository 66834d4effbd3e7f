"""What the onboard link reports: command outcomes, the kinds of action, the events `LinkCore.take_events`
returns (`LinkEvent`), and the link's counters (`LinkStats`).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from onboard.vehicle.telemetry import Sample
from skybid.flavors import Flavor, FlightMode
from skybid.mavcodec import CodecStats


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
    # Control timing against a free-running autopilot (it never waits for us): an application answer to a
    # sample that a newer one had already superseded is late; a sample the application never took is missed
    # (counted by the adapter, which keeps only the newest); the largest vehicle-time lag of an answer.
    late_answers: int = 0
    missed_samples: int = 0
    max_answer_lag_s: float = 0.0
    commands_sent: int = 0
    command_retries: int = 0
    stream_requests: int = 0
