"""Fly the dynamics calibration sequence (`tests.fidelity.dynamics.SEQUENCE`) with a blocking pymavlink client,
as the onboard module flies: every LOCAL_POSITION_NED sample (50 Hz) is answered with one
SET_POSITION_TARGET_LOCAL_NED stamped with the sample's ``time_boot_ms``; phases advance in vehicle time.

Take-off by command (PX4: NAV_TAKEOFF to MIS_TAKEOFF_ALT in Hold, then OFFBOARD; ArduPilot: GUIDED, arm,
NAV_TAKEOFF 10 m, quiet until it is up, as a GUIDED setpoint would cancel it), then the phases, then
MAV_CMD_NAV_LAND until the vehicle disarms. The same code flies the real autopilot (record_dynamics.py) and
skybid's flavour (test_dynamics_alike.py).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

from tests.fidelity.dynamics import SEQUENCE, TAKEOFF_ALT_M, Kind, Phase, Sample, Trace, Vec3, min_jerk
from tests.fidelity.mav import MavClient

PREARM_BIT = 0x10000000  # MAV_SYS_STATUS_PREARM_CHECK
MAV_FRAME_LOCAL_NED = 1
IGNORE_POS, IGNORE_VEL, IGNORE_ACC, IGNORE_YAW, IGNORE_YAW_RATE = 0x007, 0x038, 0x1C0, 0x400, 0x800
NO_YAW = IGNORE_YAW | IGNORE_YAW_RATE  # each vehicle keeps its heading: the steps are about translation
MASKS = {Kind.HOLD: IGNORE_VEL | IGNORE_ACC | NO_YAW, Kind.POSITION: IGNORE_VEL | IGNORE_ACC | NO_YAW,
         Kind.VELOCITY: IGNORE_POS | IGNORE_ACC | NO_YAW, Kind.ACCELERATION: IGNORE_POS | IGNORE_VEL | NO_YAW,
         Kind.FULL: NO_YAW}


class FlightError(RuntimeError):
    pass


def _add(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


class Flight:
    def __init__(self, client: MavClient, flavor: str, log: Callable[[str], None] | None = None,
                 wall_timeout_s: float = 900.0) -> None:
        self.c = client
        self.ap = flavor == "ardupilot"
        self.log = log or (lambda line: None)
        self.deadline = time.monotonic() + wall_timeout_s
        self.samples: list[Sample] = []
        self.last: Any = None  # the newest LOCAL_POSITION_NED
        self.armed = False
        self.custom_mode = -1
        self.phase = "ground"
        self.quiet = False  # ArduPilot's GUIDED take-off: a setpoint would cancel it
        self.hold_ned: Vec3 | None = None
        self.phase_start_ms: dict[str, int] = {}
        self.anchor: dict[str, Vec3] = {}
        self.disarmed_ms: int | None = None
        self.ground_down_m = 0.0
        self.acks: dict[int, int] = {}
        self.texts: list[str] = []
        self.params_seen: set[str] = set()  # names of the PARAM_VALUEs that came
        self.stamps: list[int] = []  # the newest sample times (the stream's rate)
        self.prearm_ok: bool | None = None  # SYS_STATUS's pre-arm health bit, once one came
        self._current: Phase | None = None

    # -- messages ------------------------------------------------------------------------------------------
    def pump(self, timeout_s: float = 0.2) -> Any | None:
        if time.monotonic() > self.deadline:
            raise FlightError(f"wall time-out in phase {self.phase}")
        m = self.c.recv_one(timeout_s)
        if m is None:
            return None
        kind = m.get_type()
        if kind == "LOCAL_POSITION_NED":
            self._on_sample(m)
        elif kind == "HEARTBEAT" and m.get_srcComponent() == 1:
            armed = bool(m.base_mode & 0x80)
            if self.armed and not armed and self.phase == "land" and self.disarmed_ms is None and self.last:
                self.disarmed_ms = int(self.last.time_boot_ms)
            self.armed = armed
            self.custom_mode = int(m.custom_mode)
        elif kind == "PARAM_VALUE":
            self.params_seen.add(str(m.param_id).rstrip("\x00"))
        elif kind == "SYS_STATUS":
            self.prearm_ok = bool(m.onboard_control_sensors_health & PREARM_BIT)
        elif kind == "COMMAND_ACK":
            self.acks[int(m.command)] = int(m.result)
        elif kind == "STATUSTEXT":
            text = str(m.text).rstrip("\x00")
            self.texts.append(text)
            self.log(f"    [{self.phase}] {text}")
            if ("isarm" in text and "denied" not in text and self.phase == "land" and self.disarmed_ms is None
                    and self.last is not None):
                self.disarmed_ms = int(self.last.time_boot_ms)
        return m

    def _on_sample(self, m: Any) -> None:
        self.last = m
        if not self.stamps or m.time_boot_ms > self.stamps[-1]:
            self.stamps.append(int(m.time_boot_ms))
            del self.stamps[:-40]
        pos, vel = (float(m.x), float(m.y), float(m.z)), (float(m.vx), float(m.vy), float(m.vz))
        t_ms = int(m.time_boot_ms)
        if self.phase not in ("ground", "ready"):
            self.samples.append(Sample(t_ms, self.phase, pos, vel))
        if self.quiet:
            return
        self._answer(t_ms, pos)

    def _answer(self, t_ms: int, here: Vec3) -> None:
        ph = self._current
        zero = (0.0, 0.0, 0.0)
        if ph is None:
            hold = self.hold_ned or here
            self._send(t_ms, IGNORE_VEL | IGNORE_ACC | NO_YAW, hold, zero, zero)
            return
        start = self.phase_start_ms.setdefault(ph.id, t_ms)
        if ph.id not in self.anchor:
            self.anchor[ph.id] = self.hold_ned if self.hold_ned is not None else here
            if ph.kind in (Kind.POSITION, Kind.FULL):
                self.hold_ned = _add(self.anchor[ph.id], ph.value_ned)
            elif ph.kind in (Kind.VELOCITY, Kind.ACCELERATION):
                self.hold_ned = None
        anchor = self.anchor[ph.id]
        t_s = (t_ms - start) / 1000.0
        if ph.kind is Kind.HOLD:
            self._send(t_ms, MASKS[ph.kind], anchor, zero, zero)
        elif ph.kind is Kind.POSITION:
            self._send(t_ms, MASKS[ph.kind], _add(anchor, ph.value_ned), zero, zero)
        elif ph.kind is Kind.VELOCITY:
            self._send(t_ms, MASKS[ph.kind], zero, ph.value_ned, zero)
        elif ph.kind is Kind.ACCELERATION:
            self._send(t_ms, MASKS[ph.kind], zero, zero, ph.value_ned)
        else:
            p, v, a = min_jerk(ph.value_ned, ph.move_s, t_s)
            self._send(t_ms, MASKS[ph.kind], _add(anchor, p), v, a)

    def _send(self, t_ms: int, mask: int, pos: Vec3, vel: Vec3, acc: Vec3) -> None:
        self.c.mav.set_position_target_local_ned_send(t_ms, self.c.target_system, self.c.target_component,
                                                      MAV_FRAME_LOCAL_NED, mask, *pos, *vel, *acc, 0.0, 0.0)

    def wait(self, pred: Callable[[], bool], timeout_s: float, what: str) -> None:
        end = time.monotonic() + timeout_s
        while not pred():
            if time.monotonic() > end:
                raise FlightError(f"time-out waiting for {what} (texts {self.texts[-5:]})")
            self.pump()

    def wait_vehicle_s(self, seconds: float) -> None:
        """Pump until ``seconds`` of vehicle time (sample stamps) have passed."""
        self.wait(lambda: self.last is not None, 30.0, "position samples")
        t0 = int(self.last.time_boot_ms)
        self.wait(lambda: int(self.last.time_boot_ms) - t0 >= seconds * 1000, 60.0 + seconds * 5, f"{seconds} s")

    def command(self, cmd: int, *params: float, retries: int = 3) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        for _ in range(retries):
            self.acks.pop(cmd, None)
            self.c.mav.command_long_send(self.c.target_system, self.c.target_component, cmd, 0, *p)
            end = time.monotonic() + 3.0
            while cmd not in self.acks and time.monotonic() < end:
                self.pump()
            if cmd in self.acks:
                return self.acks[cmd]
        raise FlightError(f"no COMMAND_ACK for {cmd}")

    def set_param(self, name: str, value: float) -> None:
        for _ in range(5):
            self.params_seen.discard(name)
            self.c.mav.param_set_send(self.c.target_system, self.c.target_component, name.encode(), value, 9)
            end = time.monotonic() + 2.0
            while name not in self.params_seen and time.monotonic() < end:
                self.pump()
            if name in self.params_seen:
                return
        raise FlightError(f"no PARAM_VALUE for {name}")

    # -- the flight ----------------------------------------------------------------------------------------
    def fly(self) -> Trace:
        self._request_streams()  # ArduPilot streams nothing unasked
        self._wait_ready()
        self.ground_down_m = float(self.last.z)
        if self.ap:
            self._takeoff_ardupilot()
        else:
            self._takeoff_px4()
        for ph in SEQUENCE:
            self.phase, self._current = ph.id, ph
            self.log(f"  {ph.id}")
            self.wait_vehicle_s(ph.duration_s)
        self.phase, self._current = "land", None
        self.phase_start_ms["land"] = int(self.last.time_boot_ms)
        result = self.command(21, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)  # MAV_CMD_NAV_LAND, here
        if result != 0:
            raise FlightError(f"NAV_LAND refused ({result})")
        self.wait(lambda: self.disarmed_ms is not None, 240.0, "disarm after landing")
        self.wait_vehicle_s(0.5)
        return Trace(tuple(self.samples), dict(self.phase_start_ms), dict(self.anchor), self.disarmed_ms,
                     self.ground_down_m)

    def _request_streams(self) -> None:
        for msg_id, interval_us in ((32, 20000), (1, 500000)):  # LOCAL_POSITION_NED 50 Hz, SYS_STATUS 2 Hz
            self.c.mav.command_long_send(self.c.target_system, self.c.target_component, 511, 0, msg_id,
                                         interval_us, 0, 0, 0, 0, 0)

    def _wait_ready(self) -> None:
        self.phase = "ready"
        asked = time.monotonic()

        def fast() -> bool:  # LOCAL_POSITION_NED at 50 Hz (PX4's default on this link is 30 Hz)
            st = self.stamps
            return len(st) >= 20 and (st[-1] - st[-20]) / 19 <= 25

        def check() -> bool:
            # A request sent before the autopilot has been heard is lost (udpin), and ArduCopter forgets
            # intervals set while it boots: ask again until both streams come at their rates.
            nonlocal asked
            if (self.prearm_ok is None or not fast()) and time.monotonic() - asked > 3.0:
                self._request_streams()
                asked = time.monotonic()
            return bool(self.prearm_ok) and fast()

        self.wait(check, 180.0, "pre-arm checks and 50 Hz positions")
        self.wait_vehicle_s(1.0)

    def _takeoff_px4(self) -> None:
        self.set_param("MIS_TAKEOFF_ALT", TAKEOFF_ALT_M)
        here = (float(self.last.x), float(self.last.y), self.ground_down_m - TAKEOFF_ALT_M)
        self.hold_ned = here  # streamed from now on: OFFBOARD needs the stream before it is entered
        for _ in range(5):
            if self.command(400, 1) == 0:
                break
            self.wait_vehicle_s(1.0)
        else:
            raise FlightError("arming refused")
        self.phase = "takeoff"
        self.phase_start_ms["takeoff"] = int(self.last.time_boot_ms)
        if self.command(22, math.nan, 0, 0, math.nan, math.nan, math.nan, math.nan) != 0:
            raise FlightError("NAV_TAKEOFF refused")
        self.wait(lambda: self.ground_down_m - float(self.last.z) >= TAKEOFF_ALT_M - 0.3, 60.0, "take-off altitude")
        self.wait_vehicle_s(4.0)
        self.hold_ned = (float(self.last.x), float(self.last.y), self.ground_down_m - TAKEOFF_ALT_M)
        if self.command(176, 1, 6, 0) != 0:  # OFFBOARD
            raise FlightError("OFFBOARD refused")
        self.wait_vehicle_s(1.0)

    def _takeoff_ardupilot(self) -> None:
        self.quiet = True
        for _ in range(60):
            if self.command(176, 1, 4) == 0:  # GUIDED (needs a position estimate)
                break
            self.wait_vehicle_s(1.0)
        else:
            raise FlightError("GUIDED refused")
        for _ in range(30):
            if self.command(400, 1) == 0:
                break
            self.wait_vehicle_s(1.0)
        else:
            raise FlightError("arming refused")
        self.phase = "takeoff"
        self.phase_start_ms["takeoff"] = int(self.last.time_boot_ms)
        if self.command(22, 0, 0, 0, 0, 0, 0, TAKEOFF_ALT_M) != 0:
            raise FlightError("NAV_TAKEOFF refused")
        self.wait(lambda: self.ground_down_m - float(self.last.z) >= TAKEOFF_ALT_M - 0.3, 60.0, "take-off altitude")
        self.wait_vehicle_s(4.0)
        self.hold_ned = (float(self.last.x), float(self.last.y), self.ground_down_m - TAKEOFF_ALT_M)
        self.quiet = False


def fly(client: MavClient, flavor: str, log: Callable[[str], None] | None = None) -> Trace:
    return Flight(client, flavor, log).fly()
