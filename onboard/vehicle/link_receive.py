"""Receiving: which frames come from our vehicle, what each message changes in the link's state, and the vehicle
clock read from the ``time_boot_ms`` of telemetry.

Discovery
---------
The first HEARTBEAT from component 1 of a real autopilot (not a GCS, not autopilot INVALID)
fixes the vehicle (sysid, flavour from ``autopilot``: 12 PX4, 3 ArduPilot, or the configured override).
Frames from anyone else, malformed values and garbage between frames are counted and dropped.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from onboard.vehicle.link_config import (
    MAV_AUTOPILOT_INVALID,
    MAV_COMP_ID_AUTOPILOT1,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_IN_PROGRESS,
    MAV_TYPE_GCS,
    MAV_TYPE_ONBOARD_CONTROLLER,
    MODE_FLAG_CUSTOM_MODE_ENABLED,
    MODE_FLAG_SAFETY_ARMED,
    MSG_ATTITUDE,
    MSG_ATTITUDE_QUATERNION,
    MSG_BATTERY_STATUS,
    MSG_EXTENDED_SYS_STATE,
    MSG_GLOBAL_POSITION_INT,
    MSG_HEARTBEAT,
    MSG_HOME_POSITION,
    MSG_LOCAL_POSITION_NED,
    MSG_SYS_STATUS,
    MSG_SYSTEM_TIME,
    SYS_STATUS_PREARM_CHECK,
)
from onboard.vehicle.link_events import (
    CommandOutcome,
    LinkRestored,
    ModeChanged,
    NewSample,
    StatusText,
    VehicleFound,
    VehicleRebooted,
)
from onboard.vehicle.link_supervision import HEARTBEAT_GAP_S, LinkSupervision
from onboard.vehicle.telemetry import Attitude, Battery, GlobalPosition, Home, LandedState, Sample
from skybid import flavors, frames
from skybid.flavors import Flavor
from skybid.mavcodec import MAVLinkMessage

_REBOOT_BACKSTEP_MS = 2000  # time_boot_ms going back further than this means the vehicle rebooted


class LinkReceiver(LinkSupervision):
    """The receiving layer of `LinkCore` (not used on its own)."""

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
        if cmd is None:  # a late duplicate, or a second answer (PX4's DO_SET_MODE: receipt, then the result)
            if int(m.result) not in (MAV_RESULT_ACCEPTED, MAV_RESULT_IN_PROGRESS):
                self._late_refusals[int(m.command)] = self._late_refusals.get(int(m.command), 0) + 1
            return
        if int(m.result) == MAV_RESULT_IN_PROGRESS:
            cmd.deadline = self._deadline(self.config.in_progress_timeout_s)
            return
        self._finish_command(cmd, CommandOutcome.from_result(int(m.result)))

    def _on_reboot(self, time_boot_ms: int) -> None:
        self._events.append(VehicleRebooted(time_boot_ms))
        self._home = None
        self._start_streams()


_HANDLERS: dict[int, Callable[[LinkReceiver, MAVLinkMessage], None]] = {
    MSG_HEARTBEAT: LinkReceiver._on_heartbeat,
    MSG_SYS_STATUS: LinkReceiver._on_sys_status,
    MSG_SYSTEM_TIME: LinkReceiver._on_timestamped,
    MSG_ATTITUDE: LinkReceiver._on_attitude,
    MSG_ATTITUDE_QUATERNION: LinkReceiver._on_timestamped,
    MSG_LOCAL_POSITION_NED: LinkReceiver._on_local_position,
    MSG_GLOBAL_POSITION_INT: LinkReceiver._on_global_position,
    MSG_BATTERY_STATUS: LinkReceiver._on_battery_status,
    MSG_HOME_POSITION: LinkReceiver._on_home_position,
    MSG_EXTENDED_SYS_STATE: LinkReceiver._on_extended_sys_state,
    77: LinkReceiver._on_command_ack,  # COMMAND_ACK
    253: LinkReceiver._on_statustext,  # STATUSTEXT
}
