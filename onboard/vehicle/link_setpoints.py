"""Answering every position sample with a setpoint stamped with the sample's time, and encoding it as
SET_POSITION_TARGET_LOCAL_NED.

Samples and lockstep
--------------------
Every LOCAL_POSITION_NED becomes a `Sample`. Each one is answered with a
SET_POSITION_TARGET_LOCAL_NED stamped with the sample's ``time_boot_ms``: by the application while it has
control (`take_control` .. `release_control`, `NewSample` events, `answer`), otherwise at once by the core
with a hold-position setpoint (which the vehicle stores but only acts on in OFFBOARD / GUIDED). A lockstep
simulator steps only when the newest position telemetry has been answered, so answering every sample keeps
it deterministic and never waiting on its grace period.
"""

from __future__ import annotations

import math

from onboard.vehicle.link_commands import LinkCommands
from onboard.vehicle.link_config import MAV_COMP_ID_AUTOPILOT1, MAV_FRAME_LOCAL_NED, LinkConfig, LocalProtocolError
from onboard.vehicle.telemetry import (
    AccelerationSetpoint,
    PositionSetpoint,
    Sample,
    Setpoint,
    TrajectorySetpoint,
    VelocitySetpoint,
)
from skybid import frames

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
#: Position, velocity, acceleration + yaw = 0x0800; without yaw 0x0C00.
MASK_TRAJECTORY_YAW = _IGNORE_YAW_RATE


class LinkSetpoints(LinkCommands):
    """The setpoint layer of `LinkCore` (not used on its own)."""

    def __init__(self, config: LinkConfig) -> None:
        super().__init__(config)
        # setpoints
        self._app_control = False
        self._quiet = False  # no automatic answers (ArduPilot's GUIDED takeoff)
        self._clock_held = False  # no automatic answers: the application holds a lockstep world's clock
        self._hold: PositionSetpoint | None = None
        self._last_setpoint: Setpoint | None = None
        self._last_stamp_ms = -1
        self._streak_start_s: float | None = None
        self._last_setpoint_s: float | None = None

    @property
    def has_control(self) -> bool:
        return self._app_control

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
        if self._sample is not None and self._sample.time_boot_ms > sample.time_boot_ms:
            self.stats.late_answers += 1
        if self._vehicle_s is not None:
            self.stats.max_answer_lag_s = max(self.stats.max_answer_lag_s,
                                              self._vehicle_s - sample.time_boot_ms / 1000.0)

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
        elif isinstance(sp, TrajectorySetpoint):
            pos, vel, acc = (frames.enu_to_ned(sp.pos_enu_m), frames.enu_to_ned(sp.vel_enu_m_s),
                             frames.enu_to_ned(sp.acc_enu_m_s2))
            mask = MASK_TRAJECTORY_YAW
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


def _setpoint_values(sp: Setpoint) -> tuple[float, ...]:
    if isinstance(sp, AccelerationSetpoint):
        return sp.acc_enu_m_s2
    if isinstance(sp, VelocitySetpoint):
        return sp.vel_enu_m_s
    if isinstance(sp, TrajectorySetpoint):
        return (*sp.pos_enu_m, *sp.vel_enu_m_s, *sp.acc_enu_m_s2)
    return sp.pos_enu_m
