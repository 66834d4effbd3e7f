"""The vehicle's telemetry streams: which messages each flavour sends unasked and at what rate, how a client
changes that (SET_MESSAGE_INTERVAL, ArduPilot's REQUEST_DATA_STREAM groups), and the builders that turn the
world's ground truth and the autopilot's state into each message (NED/FRD on the wire, ENU/FLU inside).
"""

from __future__ import annotations

import logging
import math

from simvehicle.mavlink.base import (
    ATTITUDE,
    ATTITUDE_QUATERNION,
    BATTERY_STATUS,
    EKF_STATUS_REPORT,
    EXTENDED_SYS_STATE,
    GLOBAL_POSITION_INT,
    GPS_RAW_INT,
    HEARTBEAT,
    HOME_POSITION,
    LOCAL_POSITION_NED,
    MAV_STATE_ACTIVE,
    MAV_STATE_EMERGENCY,
    MAV_STATE_STANDBY,
    MAV_TYPE_QUADROTOR,
    MISSION_CURRENT,
    POSITION_TARGET_LOCAL_NED,
    SYS_STATUS,
    SYSTEM_TIME,
    VFR_HUD,
    Channel,
    ServerBase,
)
from skybid import flavors, frames
from skybid.flavors import Flavor
from skybid.mavcodec import MAVLinkMessage
from skybid.mavenums import MavResult

log = logging.getLogger(__name__)

# SYS_STATUS sensor bits.
_SENSORS = 0x1 | 0x2 | 0x4 | 0x8 | 0x20 | 0x200000 | 0x2000000  # gyro accel mag baro gps ahrs battery
_GEOFENCE = 0x100000
_PREARM = 0x10000000

# Default stream rates (Hz). PX4 streams unasked; ArduPilot only sends HEARTBEAT until asked.
PX4_STREAMS_HZ: dict[int, float] = {
    HEARTBEAT: 1, SYS_STATUS: 2, EXTENDED_SYS_STATE: 1, BATTERY_STATUS: 1, SYSTEM_TIME: 1, MISSION_CURRENT: 1,
    GPS_RAW_INT: 2, GLOBAL_POSITION_INT: 10, LOCAL_POSITION_NED: 10, ATTITUDE: 10, ATTITUDE_QUATERNION: 10,
    VFR_HUD: 4, POSITION_TARGET_LOCAL_NED: 2, HOME_POSITION: 0.5,
}
ARDUPILOT_STREAMS_HZ: dict[int, float] = {HEARTBEAT: 1}

# ArduPilot's REQUEST_DATA_STREAM groups (MAV_DATA_STREAM) -> the messages we produce in each.
_STREAM_GROUPS: dict[int, tuple[int, ...]] = {
    2: (SYS_STATUS, GPS_RAW_INT, MISSION_CURRENT),  # EXTENDED_STATUS
    6: (GLOBAL_POSITION_INT,),  # POSITION (LOCAL_POSITION_NED is not in it on the real ArduPilot)
    10: (ATTITUDE,),  # EXTRA1
    11: (VFR_HUD,),  # EXTRA2
    12: (SYSTEM_TIME, BATTERY_STATUS, EXTENDED_SYS_STATE, EKF_STATUS_REPORT),  # EXTRA3
}
_STREAM_GROUPS[0] = tuple(m for group in _STREAM_GROUPS.values() for m in group)


class Streams(ServerBase):
    """Stream configuration and the message builders."""

    def _on_request_data_stream(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        group = _STREAM_GROUPS.get(m.req_stream_id, ())
        for mid in group:
            if m.start_stop and m.req_message_rate > 0:
                ch.intervals_s[mid] = 1.0 / m.req_message_rate
                ch.next_due_s[mid] = now
            else:
                ch.intervals_s.pop(mid, None)

    def _set_interval(self, ch: Channel, mid: int, interval_us: float, now: float) -> MavResult:
        if mid not in BUILDERS or (mid == EKF_STATUS_REPORT and self.flavor is Flavor.PX4):
            log.info("vehicle %d: SET_MESSAGE_INTERVAL for message %d, which it does not produce", self.sysid, mid)
            return self.autopilot.UNKNOWN_INTERVAL_RESULT
        if not math.isfinite(interval_us) or interval_us < -1:
            return MavResult.DENIED
        if interval_us == -1:
            ch.intervals_s.pop(mid, None)
        elif interval_us == 0:
            defaults = PX4_STREAMS_HZ if self.flavor is Flavor.PX4 else ARDUPILOT_STREAMS_HZ
            if mid in defaults:
                ch.intervals_s[mid] = 1.0 / defaults[mid]
            else:
                ch.intervals_s.pop(mid, None)
        else:
            ch.intervals_s[mid] = max(interval_us * 1e-6, 0.0)
            ch.next_due_s[mid] = now
        return MavResult.ACCEPTED

    def _heartbeat_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        ap = self.autopilot
        tel = self._tel()
        if tel.depleted:
            status = MAV_STATE_EMERGENCY
        elif ap.armed and (ap.in_air or self.flavor is Flavor.PX4):
            status = MAV_STATE_ACTIVE  # ArduCopter: STANDBY while land_complete, armed or not
        elif ap.booting(now):
            status = ap.BOOT_SYSTEM_STATUS  # PX4 UNINIT, ArduPilot BOOT until its boot timeline's standby
        else:
            status = MAV_STATE_STANDBY
        return ch.codec.mav.heartbeat_encode(MAV_TYPE_QUADROTOR, self.flavor.mav_autopilot,
                                             flavors.base_mode(self.flavor, ap.mode, ap.armed),
                                             flavors.encode_mode(self.flavor, ap.mode), status, 3)

    def _sys_status_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        ap = self.autopilot
        tel = self._tel()
        health = _SENSORS | _GEOFENCE
        if ap.prearm_ok(now) and not tel.depleted:
            health |= _PREARM
        present = _SENSORS | _GEOFENCE | _PREARM
        return ch.codec.mav.sys_status_encode(present, present, health, 200, self._voltage_mv(),
                                              int(tel.current_a * 100), int(round(ap.soc_frac() * 100)),
                                              0, 0, 0, 0, 0, 0)

    def _voltage_mv(self) -> int:
        # 4S LiPo, 16.8 V full to 14.0 V empty, linear in charge (no sag: the paper's battery model).
        return int(14000 + 2800 * self._tel().soc_frac)

    def _battery_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        ap = self.autopilot
        tel = self._tel()
        cell = self._voltage_mv() // 4
        voltages = [cell] * 4 + [65535] * 6
        return ch.codec.mav.battery_status_encode(0, 0, 1, 32767, voltages, int(tel.current_a * 100),
                                                  int(tel.charge_used_ah * 1000), -1,
                                                  int(round(ap.soc_frac() * 100)))

    def _local_position_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        tel = self._tel()
        x, y, z = frames.enu_to_ned(tel.pos_enu_m)
        vx, vy, vz = frames.enu_to_ned(tel.vel_enu_m_s)
        return ch.codec.mav.local_position_ned_encode(int(round(now * 1000)), x, y, z, vx, vy, vz)

    def _global_position_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        tel = self._tel()
        lat, lon, alt = self.origin.to_geodetic(tel.pos_enu_m)
        vn, ve, vd = frames.enu_to_ned(tel.vel_enu_m_s)
        rel = tel.pos_enu_m[2] - self.autopilot.home_enu_m[2]
        hdg = int(round(math.degrees(frames.wrap_pi(math.pi / 2 - tel.yaw_rad)) * 100)) % 36000
        return ch.codec.mav.global_position_int_encode(
            int(round(now * 1000)), frames.deg_to_e7(lat), frames.deg_to_e7(lon), frames.m_to_mm(alt),
            frames.m_to_mm(rel), frames.m_s_to_cm_s(vn), frames.m_s_to_cm_s(ve), frames.m_s_to_cm_s(vd), hdg)

    def _gps_raw_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        tel = self._tel()
        lat, lon, alt = self.origin.to_geodetic(tel.pos_enu_m)
        speed = math.hypot(tel.vel_enu_m_s[0], tel.vel_enu_m_s[1])
        cog = int(round(math.degrees(math.atan2(tel.vel_enu_m_s[0], tel.vel_enu_m_s[1])) * 100)) % 36000
        return ch.codec.mav.gps_raw_int_encode(int(now * 1e6), 3, frames.deg_to_e7(lat), frames.deg_to_e7(lon),
                                               frames.m_to_mm(alt), 80, 120, frames.m_s_to_cm_s(speed), cog, 14)

    def _attitude_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        tel = self._tel()
        r, p, y = frames.euler_enu_to_ned(tel.roll_rad, tel.pitch_rad, tel.yaw_rad)
        wx, wy, wz = frames.rates_flu_to_frd(tel.rates_flu_rad_s)
        return ch.codec.mav.attitude_encode(int(round(now * 1000)), r, p, y, wx, wy, wz)

    def _attitude_quaternion_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        tel = self._tel()
        r, p, y = frames.euler_enu_to_ned(tel.roll_rad, tel.pitch_rad, tel.yaw_rad)
        q = frames.quat_from_euler(r, p, y)
        wx, wy, wz = frames.rates_flu_to_frd(tel.rates_flu_rad_s)
        return ch.codec.mav.attitude_quaternion_encode(int(round(now * 1000)), q[0], q[1], q[2], q[3], wx, wy, wz)

    def _home_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        home = self.autopilot.home_enu_m
        lat, lon, alt = self.origin.to_geodetic(home)
        x, y, z = frames.enu_to_ned(home)
        return ch.codec.mav.home_position_encode(frames.deg_to_e7(lat), frames.deg_to_e7(lon), frames.m_to_mm(alt),
                                                 x, y, z, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(now * 1e6))

    def _ekf_status_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        # EKF_STATUS_REPORT flags: attitude, velocities and positions once the EKF uses GPS.
        ap = self.autopilot
        flags = 0x33F if ap.prearm_ok(now) and ap.position_valid(now) else 0x401  # else attitude + UNINITIALIZED
        return ch.codec.mav.ekf_status_report_encode(flags, 0.1, 0.1, 0.1, 0.1, 0.0)

    def _extended_sys_state_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        return ch.codec.mav.extended_sys_state_encode(0, int(self.autopilot.landed_state))

    def _system_time_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        return ch.codec.mav.system_time_encode(int((self.epoch_unix_s + now) * 1e6), int(round(now * 1000)))

    def _vfr_hud_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        tel = self._tel()
        speed = math.hypot(tel.vel_enu_m_s[0], tel.vel_enu_m_s[1])
        heading = int(round(math.degrees(frames.wrap_pi(math.pi / 2 - tel.yaw_rad)))) % 360
        max_thrust = self.vehicle.spec.quad.max_thrust_n
        throttle = int(round(100 * tel.thrust_n / max_thrust)) if max_thrust > 0 else 0
        _, _, alt = self.origin.to_geodetic(tel.pos_enu_m)
        return ch.codec.mav.vfr_hud_encode(speed, speed, heading, throttle, alt, tel.vel_enu_m_s[2])

    def _mission_current_msg(self, ch: Channel, now: float = 0.0) -> MAVLinkMessage:
        ap = self.autopilot
        total = len(ap.mission_items)
        return ch.codec.mav.mission_current_encode(min(ap.mission_current_reported, max(total - 1, 0)), total)

    def _position_target_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        ap = self.autopilot
        t = ap.target
        mask = 0
        pos = vel = acc = (0.0, 0.0, 0.0)
        if t.pos_enu_m is None:
            mask |= 0b111
        else:
            pos = frames.enu_to_ned(t.pos_enu_m)
        if t.vel_enu_m_s is None:
            mask |= 0b111000
        else:
            vel = frames.enu_to_ned(t.vel_enu_m_s)
        if t.acc_enu_m_s2 is None:
            mask |= 0b111000000
        else:
            acc = frames.enu_to_ned(t.acc_enu_m_s2)
        mask |= 0x800
        yaw = frames.wrap_pi(math.pi / 2 - ap.target_yaw_rad)
        return ch.codec.mav.position_target_local_ned_encode(int(round(now * 1000)), 1, mask, *pos, *vel, *acc,
                                                             yaw, 0.0)

    def _autopilot_version_msg(self, ch: Channel) -> MAVLinkMessage:
        ident = flavors.identity(self.flavor)
        uid = 0x534B594200000000 | self.sysid  # "SKYB" + sysid
        return ch.codec.mav.autopilot_version_encode(ident.capabilities, ident.flight_sw_version, 0, 0, 0,
                                                     [0] * 8, [0] * 8, [0] * 8, 0x3185, 0x5342, uid)


BUILDERS = {
    HEARTBEAT: Streams._heartbeat_msg,
    SYS_STATUS: Streams._sys_status_msg,
    SYSTEM_TIME: Streams._system_time_msg,
    GPS_RAW_INT: Streams._gps_raw_msg,
    ATTITUDE: Streams._attitude_msg,
    ATTITUDE_QUATERNION: Streams._attitude_quaternion_msg,
    LOCAL_POSITION_NED: Streams._local_position_msg,
    GLOBAL_POSITION_INT: Streams._global_position_msg,
    MISSION_CURRENT: Streams._mission_current_msg,
    VFR_HUD: Streams._vfr_hud_msg,
    POSITION_TARGET_LOCAL_NED: Streams._position_target_msg,
    BATTERY_STATUS: Streams._battery_msg,
    HOME_POSITION: Streams._home_msg,
    EXTENDED_SYS_STATE: Streams._extended_sys_state_msg,
    EKF_STATUS_REPORT: Streams._ekf_status_msg,
}


HANDLERS = {
    "REQUEST_DATA_STREAM": Streams._on_request_data_stream,
}
