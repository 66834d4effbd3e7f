"""External setpoints: SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT and SET_ATTITUDE_TARGET, checked against
what each flavour accepts (frames, type masks), converted from NED/FRD to ENU/FLU and handed to the autopilot.
Each one also marks the lockstep answer (``answered_ms``, the setpoint's ``time_boot_ms``).
"""

from __future__ import annotations

import math

from simvehicle.autopilot.interface import AttitudeTarget, Setpoint
from simvehicle.mavlink.base import Channel, ServerBase
from skybid import frames
from skybid.flavors import Flavor
from skybid.mavcodec import MAVLinkMessage


class Setpoints(ServerBase):
    """Setpoint handling of `VehicleServer`."""

    def _on_set_position_target_local_ned(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int],
                                          now: float) -> None:
        mask = m.type_mask
        frame = m.coordinate_frame
        tel = self._tel()
        yaw_ned_now = math.pi / 2 - tel.yaw_rad
        if frame not in (1, 7, 8, 9):
            ch.frames_not_for_us += 1
            return
        if self.flavor is Flavor.PX4 and frame in (7, 9):
            ch.frames_not_for_us += 1
            return

        def rot(v: tuple[float, float, float]) -> tuple[float, float, float]:
            if frame not in (8, 9):
                return v
            c, s = math.cos(yaw_ned_now), math.sin(yaw_ned_now)
            return (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])

        pos = None if mask & 0b111 else rot((m.x, m.y, m.z))
        if pos is not None and frame == 8 and self.flavor is Flavor.PX4:
            pos = None  # PX4 BODY_NED: velocity and acceleration only, the position is ignored
        if pos is not None and frame in (7, 8, 9):
            # ArduPilot: LOCAL_OFFSET_NED, BODY_NED and BODY_OFFSET_NED positions are relative to the vehicle.
            here = frames.enu_to_ned(tel.pos_enu_m)
            pos = (here[0] + pos[0], here[1] + pos[1], here[2] + pos[2])
        vel = None if mask & 0b111000 else rot((m.vx, m.vy, m.vz))
        acc = None if mask & 0b111000000 else rot((m.afx, m.afy, m.afz))
        if acc is not None and mask & 0x200 and self.flavor is Flavor.PX4:
            return  # PX4 rejects force setpoints
        # ArduPilot reads a BODY_OFFSET_NED yaw relative to the current heading.
        yaw_offset = yaw_ned_now if frame == 9 else 0.0
        self._apply_setpoint(m, mask, pos, vel, acc, now, yaw_offset)

    def _on_set_position_target_global_int(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int],
                                           now: float) -> None:
        mask = m.type_mask
        if m.coordinate_frame not in (0, 3, 5, 6, 10, 11):
            ch.frames_not_for_us += 1
            return
        pos = None
        if not mask & 0b111:
            e, n, _ = self.origin.to_enu(m.lat_int * 1e-7, m.lon_int * 1e-7, 0.0)
            if m.coordinate_frame in (0, 5):
                up = m.alt - self.origin.alt_amsl_m
            else:
                up = self.autopilot.home_enu_m[2] + m.alt
            pos = frames.enu_to_ned((e, n, up))
        vel = None if mask & 0b111000 else (m.vx, m.vy, m.vz)
        acc = None if mask & 0b111000000 else (m.afx, m.afy, m.afz)
        self._apply_setpoint(m, mask, pos, vel, acc, now)

    def _apply_setpoint(self, m: MAVLinkMessage, mask: int, pos_ned: tuple[float, float, float] | None,
                        vel_ned: tuple[float, float, float] | None, acc_ned: tuple[float, float, float] | None,
                        now: float, yaw_offset_ned: float = 0.0) -> None:
        values = [*(pos_ned or ()), *(vel_ned or ()), *(acc_ned or ())]
        if not all(math.isfinite(v) for v in values):
            return
        yaw = (None if mask & 0x400 or not math.isfinite(m.yaw)
               else frames.wrap_pi(math.pi / 2 - (m.yaw + yaw_offset_ned)))
        yaw_rate = None if mask & 0x800 or not math.isfinite(m.yaw_rate) else -m.yaw_rate
        sp = Setpoint(
            pos_enu_m=frames.ned_to_enu(pos_ned) if pos_ned else None,
            vel_enu_m_s=frames.ned_to_enu(vel_ned) if vel_ned else None,
            acc_enu_m_s2=frames.ned_to_enu(acc_ned) if acc_ned else None,
            yaw_rad=yaw, yaw_rate_rad_s=yaw_rate, type_mask=mask, time_boot_ms=m.time_boot_ms,
        )
        self.autopilot.setpoint(now, sp)
        self.answered_ms = max(self.answered_ms, m.time_boot_ms)

    def _on_set_attitude_target(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        if m.type_mask & 0x80:  # attitude ignored: body-rate control is not simulated
            ch.frames_not_for_us += 1
            return
        q = tuple(float(x) for x in m.q)
        norm = math.sqrt(sum(x * x for x in q))
        if not math.isfinite(norm) or norm < 1e-6 or not math.isfinite(m.thrust):
            return
        roll, pitch, yaw = frames.euler_from_quat((q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm))
        r, p, y = frames.euler_ned_to_enu(roll, pitch, yaw)
        self.autopilot.attitude_target(now, AttitudeTarget(r, p, y, m.thrust, m.time_boot_ms))
        self.answered_ms = max(self.answered_ms, m.time_boot_ms)


HANDLERS = {
    "SET_POSITION_TARGET_LOCAL_NED": Setpoints._on_set_position_target_local_ned,
    "SET_POSITION_TARGET_GLOBAL_INT": Setpoints._on_set_position_target_global_int,
    "SET_ATTITUDE_TARGET": Setpoints._on_set_attitude_target,
}

# Answers to position samples: a lost one still counts as answered for the lockstep clock.
SETPOINT_MESSAGES = frozenset({"SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT",
                               "SET_ATTITUDE_TARGET"})
