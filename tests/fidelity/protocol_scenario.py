"""The raw-pymavlink protocol scenario of the differential suite (issue #16, deliverable 1, pymavlink side).

One fixed list of steps, run by a blocking client against any MAVLink vehicle: the real ArduCopter or PX4
SITL (``record_protocol.py`` writes the fixtures) or skybid's simulated flavour (``test_protocol_alike.py``
compares). A step is data (``Step``: an id, an action and its arguments); running it gives an outcome:

* ``observed``: what must be alike, compared exactly (result codes, reply message types and key fields,
  timing class, counts), built only from values that do not depend on wall-clock jitter;
* ``info``: context for a human (latency, STATUSTEXTs seen, raw values), never compared.

Timing classes are of wall time: ``immediate`` (answer within 1 s), ``delayed`` (later, within the step's
window) and ``timeout`` (no answer in the window). The real autopilots answer protocol requests from their
main loop, so at a speed-up their answers stay ``immediate``; rates are measured in vehicle time
(``time_boot_ms``), so they do not depend on the speed-up either.

The scenario has two phases: right after the first HEARTBEAT (the vehicle is not ready: no position, pre-arm
checks failing) and after readiness (SYS_STATUS pre-arm bit healthy). Steps differ per autopilot only where
the protocol does (ArduPilot's mode numbers, home at mission seq 0, PX4's AMSL takeoff altitude).
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

from tests.fidelity.mav import MavClient

IMMEDIATE_S = 1.0  # generous: the machine is shared, and a loaded SITL answers late
PREARM_BIT = 0x10000000
HOME_LAT, HOME_LON = 47.397742, 8.545594
MAV_RESULT = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
              5: "IN_PROGRESS", 6: "CANCELLED", 7: "COMMAND_LONG_ONLY", 8: "COMMAND_INT_ONLY",
              9: "UNSUPPORTED_MAV_FRAME"}
MAV_MISSION_RESULT = {0: "ACCEPTED", 1: "ERROR", 2: "UNSUPPORTED_FRAME", 3: "UNSUPPORTED", 4: "NO_SPACE",
                      5: "INVALID", 6: "INVALID_PARAM1", 7: "INVALID_PARAM2", 8: "INVALID_PARAM3",
                      9: "INVALID_PARAM4", 10: "INVALID_PARAM5_X", 11: "INVALID_PARAM6_Y", 12: "INVALID_PARAM7",
                      13: "INVALID_SEQUENCE", 14: "DENIED", 15: "OPERATION_CANCELLED"}
# Autopilot capability bits a client acts on (MAVSDK, QGC); the rest are informational.
CAPABILITY_BITS = {"MISSION_FLOAT": 1, "PARAM_FLOAT": 2, "MISSION_INT": 4, "COMMAND_INT": 8,
                   "PARAM_ENCODE_BYTEWISE": 16, "FTP": 32, "SET_ATTITUDE_TARGET": 64,
                   "SET_POSITION_TARGET_LOCAL_NED": 128, "SET_POSITION_TARGET_GLOBAL_INT": 256,
                   "TERRAIN": 512, "FLIGHT_TERMINATION": 2048, "COMPASS_CALIBRATION": 4096, "MAVLINK2": 8192,
                   "MISSION_FENCE": 16384, "MISSION_RALLY": 32768, "PARAM_ENCODE_C_CAST": 131072}


@dataclass(frozen=True)
class Step:
    id: str
    action: str
    args: dict[str, Any] = field(default_factory=dict)
    window_s: float = 3.0
    note: str = ""

    def as_json(self) -> dict[str, Any]:
        return asdict(self)


def _cmd(step_id: str, command: int, *params: float, note: str = "", **extra: Any) -> Step:
    p = [*params, *([0.0] * (7 - len(params)))]
    return Step(step_id, "command", {"command": command, "params": p, **extra}, note=note)


def _item(seq: int, command: int, frame: int, lat: float, lon: float, alt: float, *p: float) -> dict[str, Any]:
    pp = [*p, *([0.0] * (4 - len(p)))]
    return {"seq": seq, "command": command, "frame": frame, "params": pp, "lat": lat, "lon": lon, "alt": alt}


def scenario(autopilot: str) -> list[Step]:
    """The steps for ``autopilot`` ("px4" or "ardupilot")."""
    ap = autopilot == "ardupilot"
    # mode numbers: ArduPilot DO_SET_MODE p2 = mode; PX4 p2 = main mode, p3 = sub mode
    guided = (1, 4, 0) if ap else (1, 4, 3)  # GUIDED / AUTO.LOITER (Hold): both need a position estimate
    poshold = (1, 5, 0) if ap else (1, 3, 0)  # LOITER / POSCTL
    land = (1, 9, 0) if ap else (1, 4, 6)

    def mode_of(p: tuple[int, int, int]) -> int:  # the HEARTBEAT custom_mode that mode means
        return p[1] if ap else (p[1] << 16) | (p[2] << 24)

    known_param = ("WPNAV_SPEED", 9) if ap else ("MPC_XY_VEL_MAX", 9)
    int_param = ("LAND_SPEED", 4) if ap else ("COM_ARM_MAG_ANG", 6)
    read_only = "STAT_BOOTCNT" if ap else "CAL_ACC0_ID"
    wp = [_item(0, 22, 6, HOME_LAT, HOME_LON, 10.0), _item(1, 16, 6, HOME_LAT + 2e-4, HOME_LON, 10.0),
          _item(2, 21, 6, HOME_LAT + 2e-4, HOME_LON, 0.0)]
    home_first = [_item(0, 16, 0, HOME_LAT, HOME_LON, 488.0)] + [{**it, "seq": it["seq"] + 1} for it in wp]
    good = home_first if ap else wp
    bad_cmd = [*good[:-1], {**good[-1], "command": 31999}]
    bad_lat = [*good[:-1], {**good[-1], "lat": 123.0}]
    takeoff_alt = 10.0 if ap else 488.0 + 10.0  # ArduPilot: above home; PX4: AMSL
    steps = [
        Step("heartbeat_at_boot", "heartbeat"),
        _cmd("arm_not_ready", 400, 1, note="pre-arm checks still failing", expect={"armed": True}),
        _cmd("takeoff_disarmed", 22, *([math.nan] * 4 if not ap else [0.0] * 4), math.nan if not ap else 0.0,
             math.nan if not ap else 0.0, takeoff_alt, ensure_disarmed=True, expect={"armed": True}),
        _cmd("mode_needs_position_before_position", 176, *guided, ensure_disarmed=True,
             expect={"custom_mode": mode_of(guided)},
             note="ArduCopter: before its EKF origin; PX4 SIH has a GPS fix from its first heartbeat, so this "
                  "is before ready rather than before position"),
        _cmd("mode_poshold_before_position", 176, *poshold, expect={"custom_mode": mode_of(poshold)}),
        Step("mode_restore", "restore_mode"),
        Step("autopilot_version", "request_message", {"message_id": 148, "reply": "AUTOPILOT_VERSION"}),
        _cmd("request_autopilot_capabilities", 520, 1, reply="AUTOPILOT_VERSION", reply_id=148),
        Step("protocol_version", "request_message", {"message_id": 300, "reply": "PROTOCOL_VERSION"}),
        Step("available_modes", "request_message", {"message_id": 435, "reply": "AVAILABLE_MODES"}),
        Step("request_unknown_message", "request_message", {"message_id": 9999, "reply": None}),
        _cmd("unknown_command", 31999),
        _cmd("wrong_target_system", 400, 1, target_system=99),
        _cmd("target_component_0", 520, 1, target_component=0, reply="AUTOPILOT_VERSION", reply_id=148),
        _cmd("get_message_interval", 510, 30, reply="MESSAGE_INTERVAL", reply_id=244),
        Step("set_interval_attitude_5hz", "stream_rate", {"message": "ATTITUDE", "message_id": 30,
                                                          "interval_us": 200000}, window_s=5.0),
        Step("set_interval_attitude_off", "stream_rate", {"message": "ATTITUDE", "message_id": 30,
                                                          "interval_us": -1}, window_s=4.0),
        Step("set_interval_attitude_default", "stream_rate", {"message": "ATTITUDE", "message_id": 30,
                                                              "interval_us": 0}, window_s=5.0),
        _cmd("set_interval_unknown_message", 511, 9999, 100000),
        Step("param_read_known", "param_read", {"name": known_param[0]}),
        Step("param_read_index_0", "param_read", {"index": 0}),
        Step("param_read_unknown_name", "param_read", {"name": "NO_SUCH_PARAM"}, window_s=3.0),
        Step("param_read_unknown_index", "param_read", {"index": 30000}, window_s=3.0),
        Step("param_set_float", "param_set", {"name": known_param[0], "value": 10.5 if not ap else 800.0,
                                              "type": 9, "restore": True}),
        Step("param_set_int", "param_set", {"name": int_param[0], "value": 60 if ap else 50,
                                            "type": int_param[1], "restore": True}),
        Step("param_set_int_as_int32", "param_set", {"name": int_param[0], "value": 70 if ap else 40, "type": 6,
                                                     "restore": True}, note="MAVSDK set_param_int sends INT32"),
        Step("param_set_int_as_real32", "param_set", {"name": int_param[0], "value": 80 if ap else 30, "type": 9,
                                                      "restore": True}, note="MAVProxy sends REAL32"),
        Step("param_set_out_of_range", "param_set", {"name": known_param[0], "value": 1e6, "type": 9,
                                                     "restore": True}),
        Step("param_set_nan", "param_set", {"name": known_param[0], "value": math.nan, "type": 9,
                                            "restore": True}),
        Step("param_set_read_only", "param_set", {"name": read_only, "value": 7, "type": 6 if not ap else 4,
                                                  "restore": True},
             note="ArduCopter: STAT_BOOTCNT is documented @ReadOnly; PX4 documents no read-only parameter, "
                  "CAL_ACC0_ID (written by calibration) stands in"),
        Step("param_set_unknown", "param_set", {"name": "NO_SUCH_PARAM", "value": 1.0, "type": 9}, window_s=3.0),
        Step("param_list", "param_list", window_s=20.0),
        Step("mission_count_initial", "mission_download", {"mission_type": 0}),
        Step("fence_count_initial", "mission_download", {"mission_type": 1}),
        Step("rally_count_initial", "mission_download", {"mission_type": 2}),
        Step("mission_upload_good", "mission_upload", {"items": good}),
        Step("mission_download_good", "mission_download", {"mission_type": 0}),
        Step("mission_upload_unknown_command", "mission_upload", {"items": bad_cmd}),
        Step("mission_upload_bad_latitude", "mission_upload", {"items": bad_lat}),
        Step("mission_download_after_rejects", "mission_download", {"mission_type": 0}),
        Step("mission_clear", "mission_clear", {"mission_type": 0}),
        Step("mission_count_after_clear", "mission_download", {"mission_type": 0}),
        Step("wait_ready", "wait_ready", window_s=120.0),
        Step("home_position", "request_message", {"message_id": 242, "reply": "HOME_POSITION"}),
        _cmd("get_home_position", 410, reply="HOME_POSITION", reply_id=242),
        _cmd("mode_needs_position_after_position", 176, *guided, expect={"custom_mode": mode_of(guided)}),
        _cmd("mode_land_disarmed", 176, *land, expect={"custom_mode": mode_of(land)}),
        Step("mode_restore_ready", "restore_mode"),
        _cmd("arm_ready", 400, 1, expect={"armed": True}),
        _cmd("arm_again", 400, 1, expect={"armed": True}),
        _cmd("disarm", 400, 0, expect={"armed": False}),
        _cmd("disarm_again", 400, 0, expect={"armed": False}),
        Step("heartbeat_final", "heartbeat"),
    ]
    return steps


# -- running ------------------------------------------------------------------------------------------------------

def _timing(latency_s: float | None) -> str:
    if latency_s is None:
        return "timeout"
    return "immediate" if latency_s < IMMEDIATE_S else "delayed"


def _r6(v: float) -> float | str:
    """A float32 value compared to 6 significant digits (NaN/inf as text: JSON has no NaN)."""
    if not math.isfinite(v):
        return str(v)
    return float(f"{v:.6g}")


def _name(raw: Any) -> str:
    return raw.decode(errors="replace").rstrip("\0") if isinstance(raw, bytes) else str(raw).rstrip("\0")


class Runner:
    """Runs steps against one connected vehicle; ``encoding`` decodes integer parameters."""

    def __init__(self, client: MavClient, autopilot: str) -> None:
        self.c = client
        self.autopilot = autopilot
        self.bytewise = autopilot == "px4"
        self.boot_mode: tuple[int, int] | None = None  # (base_mode, custom_mode) of the first heartbeat
        self.texts: list[str] = []

    # small helpers ----------------------------------------------------------------------------------------------
    def _wait(self, pred: Callable[[Any], bool], timeout_s: float) -> tuple[Any | None, float | None]:
        def watch(m: Any) -> bool:
            if m.get_type() == "STATUSTEXT":
                self.texts.append(_name(m.text))
            return bool(pred(m))

        msg, dt = self.c.wait(watch, timeout_s)
        return msg, (dt if msg is not None else None)

    def _settle(self, s: float = 0.2) -> None:
        self._wait(lambda m: False, s)

    def _param_value(self, m: Any) -> float | int:
        if m.param_type == 9:
            return float(m.param_value)
        if self.bytewise:
            return int(struct.unpack("<i", struct.pack("<f", m.param_value))[0])
        return int(round(m.param_value))

    def _encode(self, value: float, ptype: int) -> float:
        if ptype != 9 and self.bytewise:
            return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])
        return float(value)

    # actions ------------------------------------------------------------------------------------------------------
    def heartbeat(self, step: Step) -> tuple[dict[str, Any], dict[str, Any]]:
        m, _ = self._wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1, step.window_s)
        if m is None:
            return {"reply": None}, {}
        if self.boot_mode is None:
            self.boot_mode = (int(m.base_mode), int(m.custom_mode))
        obs = {"reply": "HEARTBEAT", "type": m.type, "autopilot": m.autopilot, "custom_mode": m.custom_mode,
               "armed": bool(m.base_mode & 128), "custom_mode_enabled": bool(m.base_mode & 1),
               "system_status": m.system_status, "mavlink_version": m.mavlink_version}
        return obs, {"base_mode": m.base_mode}

    def _observe_reply(self, reply: str, reply_id: int, window_s: float,
                       m: Any | None) -> tuple[dict[str, Any], dict[str, Any]]:
        if m is None:
            m, _ = self._wait(lambda m: m.get_msgId() == reply_id, window_s)
        obs: dict[str, Any] = {"reply": reply if m is not None else None}
        info: dict[str, Any] = {}
        if m is None:
            return obs, info
        if reply == "AUTOPILOT_VERSION":
            caps = int(m.capabilities)
            obs["capabilities"] = sorted(k for k, bit in CAPABILITY_BITS.items() if caps & bit)
            obs["sw_major_minor"] = [m.flight_sw_version >> 24, (m.flight_sw_version >> 16) & 0xFF]
            info["capabilities"] = hex(caps)
            info["flight_sw_version"] = hex(m.flight_sw_version)
        elif reply == "HOME_POSITION":
            obs["lat_lon_1e-4"] = [round(m.latitude / 1e7, 4), round(m.longitude / 1e7, 4)]
            info["altitude_mm"] = m.altitude
        elif reply == "MESSAGE_INTERVAL":
            obs["message_id"] = m.message_id
            info["interval_us"] = m.interval_us
        elif reply == "AVAILABLE_MODES" and hasattr(m, "number_modes"):
            obs["number_modes"] = m.number_modes
        return obs, info

    def _disarm(self) -> None:
        """Make sure the vehicle is disarmed before a step that needs it (an earlier step may have armed it)."""
        m, _ = self._wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1, 3.0)
        if m is not None and m.base_mode & 128:
            self.c.mav.command_long_send(self.c.target_system, self.c.target_component, 400, 0, 0, 21196,
                                         0, 0, 0, 0, 0)
            self._wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
                       and not m.base_mode & 128, 3.0)

    def command(self, step: Step) -> tuple[dict[str, Any], dict[str, Any]]:
        a = step.args
        ts = a.get("target_system", self.c.target_system)
        tc = a.get("target_component", self.c.target_component)
        reply_type, reply_id = a.get("reply"), a.get("reply_id", -1)
        early: list[Any] = []  # a requested message may come before its COMMAND_ACK

        def is_ack(m: Any) -> bool:
            if m.get_msgId() == reply_id and not early:
                early.append(m)
            return bool(m.get_type() == "COMMAND_ACK" and m.command == a["command"])

        if a.get("ensure_disarmed"):
            self._disarm()
        self.c.mav.command_long_send(ts, tc, a["command"], 0, *a["params"])
        acks: list[int] = []
        m, dt = self._wait(is_ack, step.window_s)
        while m is not None and m.result == 5:  # IN_PROGRESS: the final answer follows
            acks.append(5)
            m, _ = self._wait(is_ack, step.window_s)
        obs: dict[str, Any] = {"result": MAV_RESULT.get(m.result, m.result) if m is not None else None,
                               "timing": _timing(dt), "in_progress_first": bool(acks)}
        info: dict[str, Any] = {}
        if reply_type is not None and m is not None and m.result == 0:
            more, info = self._observe_reply(reply_type, reply_id, step.window_s, early[0] if early else None)
            obs.update(more)
            obs["reply_before_ack"] = bool(early)
        info["latency_s"] = None if dt is None else round(dt, 3)
        if "expect" in a:
            obs["state_after"] = self._state_after(a["expect"])
        return obs, info

    def _state_after(self, expect: dict[str, Any]) -> str | dict[str, Any]:
        """"as expected" once a HEARTBEAT shows the state the command asks for (armed, custom_mode) within
        3 s; else the state the last HEARTBEAT showed."""
        last: dict[str, Any] = {}

        def matches(m: Any) -> bool:
            if m.get_type() != "HEARTBEAT" or m.get_srcComponent() != 1:
                return False
            last.update(armed=bool(m.base_mode & 128), custom_mode=int(m.custom_mode))
            return all(last[k] == v for k, v in expect.items())

        m, _ = self._wait(matches, 3.0)
        return "as expected" if m is not None else {k: last.get(k) for k in expect}

    def request_message(self, step: Step) -> tuple[dict[str, Any], dict[str, Any]]:
        a = step.args
        inner = _cmd(step.id, 512, a["message_id"], reply=a["reply"], reply_id=a["message_id"])
        return self.command(Step(step.id, "command", inner.args, step.window_s))

    def restore_mode(self, step: Step) -> tuple[dict[str, Any], dict[str, Any]]:
        assert self.boot_mode is not None, "restore_mode before any heartbeat step"
        custom = self.boot_mode[1]
        if self.autopilot == "ardupilot":
            params: tuple[float, ...] = (1, custom, 0)
        else:
            params = (1, (custom >> 16) & 0xFF, (custom >> 24) & 0xFF)
        obs, info = self.command(_cmd(step.id, 176, *params))
        m, _ = self._wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1, 3.0)
        obs["back_in_boot_mode"] = m is not None and m.custom_mode == custom
        return obs, info

    def stream_rate(self, step: Step) -> tuple[dict[str, Any], dict[str, Any]]:
        a = step.args
        obs, info = self.command(_cmd(step.id, 511, a["message_id"], a["interval_us"]))
        self._settle(0.3)  # messages sent at the old rate before the change took effect
        times: list[float] = []
        t0 = time.monotonic()
        while len(times) < 12 and (left := t0 + step.window_s - time.monotonic()) > 0:
            m, _ = self._wait(lambda m: m.get_type() == a["message"], left)
            if m is None:
                break
            times.append(m.time_boot_ms / 1000)
        if len(times) >= 3 and times[-1] > times[0]:
            rate = (len(times) - 1) / (times[-1] - times[0])
            obs["rate_hz"] = round(rate) if rate < 20 else ">=20"  # fast default streams jitter: a class
            info["rate_hz"] = round(rate, 2)
        else:
            obs["rate_hz"] = 0
        info["samples"] = len(times)
        return obs, info

    def _param_reply(self, pred: Callable[[Any], bool], window_s: float) -> tuple[dict[str, Any], dict[str, Any]]:
        m, dt = self._wait(lambda m: m.get_type() in ("PARAM_VALUE", "PARAM_ERROR") and pred(m), window_s)
        obs: dict[str, Any] = {"reply": m.get_type() if m is not None else None, "timing": _timing(dt)}
        info: dict[str, Any] = {"latency_s": None if dt is None else round(dt, 3)}
        if m is not None and m.get_type() == "PARAM_VALUE":
            value = self._param_value(m)
            obs.update(name=_name(m.param_id), param_type=m.param_type,
                       value=_r6(value) if isinstance(value, float) else value)
            info.update(param_count=m.param_count, param_index=m.param_index)
        elif m is not None:
            obs["error"] = m.error
            info["name"] = _name(m.param_id)  # PX4 fills it with stray bytes when the request was by index
        return obs, info

    def param_read(self, step: Step) -> tuple[dict[str, Any], dict[str, Any]]:
        a = step.args
        name, index = a.get("name", ""), a.get("index", -1)
        self.c.mav.param_request_read_send(self.c.target_system, self.c.target_component, name.encode(), index)
        if name:
            return self._param_reply(lambda m: _name(m.param_id) == name, step.window_s)
        return self._param_reply(lambda m: getattr(m, "param_index", -2) == index, step.window_s)

    def _read_value(self, name: str) -> Any | None:
        self.c.mav.param_request_read_send(self.c.target_system, self.c.target_component, name.encode(), -1)
        m, _ = self._wait(lambda m: m.get_type() == "PARAM_VALUE" and _name(m.param_id) == name, 2.0)
        return m

    def _value_of(self, m: Any | None) -> Any:
        if m is None:
            return None
        v = self._param_value(m)
        return _r6(v) if isinstance(v, float) else v

    def param_set(self, step: Step) -> tuple[dict[str, Any], dict[str, Any]]:
        """PARAM_SET, its answer, and a read-back: was the value written (``changed``)? Restored afterwards."""
        a = step.args
        name = a["name"]
        before = self._read_value(name) if a.get("restore") else None
        self.texts.clear()
        self.c.mav.param_set_send(self.c.target_system, self.c.target_component, name.encode(),
                                  self._encode(a["value"], a["type"]), a["type"])
        obs, info = self._param_reply(lambda m: _name(m.param_id) == name, step.window_s)
        info["texts"] = list(self.texts)
        if before is not None:
            after = self._read_value(name)
            obs["value_before"] = self._value_of(before)
            obs["value_after"] = self._value_of(after)
            obs["changed"] = obs["value_after"] != obs["value_before"]
            if obs["changed"]:
                self.c.mav.param_set_send(self.c.target_system, self.c.target_component, name.encode(),
                                          before.param_value, before.param_type)
                self._wait(lambda m: m.get_type() == "PARAM_VALUE" and _name(m.param_id) == name, 2.0)
        return obs, info

    def param_list(self, step: Step) -> tuple[dict[str, Any], dict[str, Any]]:
        self.c.mav.param_request_list_send(self.c.target_system, self.c.target_component)
        got: dict[int, int] = {}
        count = None
        t0 = time.monotonic()
        last = t0
        while time.monotonic() - t0 < step.window_s and time.monotonic() - last < 2.0:
            m, _ = self._wait(lambda m: m.get_type() == "PARAM_VALUE", 0.5)
            if m is not None and m.param_index != 0xFFFF:
                got[m.param_index] = m.param_type
                count = m.param_count
                last = time.monotonic()
            if count is not None and len(got) >= count:
                break
        types: dict[str, int] = {}
        for t in got.values():
            types[str(t)] = types.get(str(t), 0) + 1
        return ({"param_count": count, "received_all": count is not None and len(got) == count, "types": types},
                {"received": len(got), "seconds": round(time.monotonic() - t0, 2)})

    # missions -----------------------------------------------------------------------------------------------------
    def mission_upload(self, step: Step) -> tuple[dict[str, Any], dict[str, Any]]:
        items = step.args["items"]
        mtype = step.args.get("mission_type", 0)
        ts, tc = self.c.target_system, self.c.target_component
        self.c.mav.mission_count_send(ts, tc, len(items), mtype)
        requests: list[str] = []
        ack = None
        t0 = time.monotonic()
        while time.monotonic() - t0 < step.window_s + len(items):
            m, _ = self._wait(lambda m: m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"),
                              step.window_s)
            if m is None:
                break
            if m.get_type() == "MISSION_ACK":
                ack = m
                break
            seq = int(m.seq)
            requests.append(f"{'INT' if m.get_type() == 'MISSION_REQUEST_INT' else 'FLOAT'}:{seq}")
            if 0 <= seq < len(items):
                it = items[seq]
                self.c.mav.mission_item_int_send(ts, tc, seq, it["frame"], it["command"], 0, 1, *it["params"],
                                                 int(round(it["lat"] * 1e7)), int(round(it["lon"] * 1e7)),
                                                 it["alt"], mtype)
            if len(requests) > 4 * len(items):
                break
        obs = {"requests": requests,
               "ack": MAV_MISSION_RESULT.get(ack.type, ack.type) if ack is not None else None}
        return obs, {"texts": list(self.texts)}

    def mission_download(self, step: Step) -> tuple[dict[str, Any], dict[str, Any]]:
        mtype = step.args.get("mission_type", 0)
        ts, tc = self.c.target_system, self.c.target_component
        self.c.mav.mission_request_list_send(ts, tc, mtype)
        m, _ = self._wait(lambda m: m.get_type() in ("MISSION_COUNT", "MISSION_ACK"), step.window_s)
        if m is None:
            return {"reply": None}, {}
        if m.get_type() == "MISSION_ACK":
            return {"reply": "MISSION_ACK", "ack": MAV_MISSION_RESULT.get(m.type, m.type)}, {}
        count = int(m.count)
        items: list[list[Any]] = []
        info_items: list[list[float]] = []
        for seq in range(count):
            self.c.mav.mission_request_int_send(ts, tc, seq, mtype)
            def is_item(m: Any, s: int = seq) -> bool:
                return bool(m.get_type() == "MISSION_ACK" or (m.get_type() == "MISSION_ITEM_INT" and m.seq == s))

            it, _ = self._wait(is_item, step.window_s)
            if it is None or it.get_type() == "MISSION_ACK":
                items.append(["missing"])
                continue
            items.append([it.seq, it.command, it.frame])
            info_items.append([it.x / 1e7, it.y / 1e7, it.z])
        self.c.mav.mission_ack_send(ts, tc, 0, mtype)  # also for count 0: PX4 stays busy until it gets one
        return {"reply": "MISSION_COUNT", "count": count, "items": items}, {"positions": info_items}

    def mission_clear(self, step: Step) -> tuple[dict[str, Any], dict[str, Any]]:
        mtype = step.args.get("mission_type", 0)
        self.c.mav.mission_clear_all_send(self.c.target_system, self.c.target_component, mtype)
        m, dt = self._wait(lambda m: m.get_type() == "MISSION_ACK", step.window_s)
        return ({"ack": MAV_MISSION_RESULT.get(m.type, m.type) if m is not None else None, "timing": _timing(dt)},
                {})

    def wait_ready(self, step: Step) -> tuple[dict[str, Any], dict[str, Any]]:
        self.c.mav.command_long_send(self.c.target_system, self.c.target_component, 511, 0, 1, 500000,
                                     0, 0, 0, 0, 0)  # SYS_STATUS at 2 Hz (ArduPilot streams nothing unasked)
        t0 = time.monotonic()
        # PX4 sets only the health bit, ArduPilot present + health: the health bit is the common signal
        m, _ = self._wait(lambda m: m.get_type() == "SYS_STATUS"
                          and m.onboard_control_sensors_health & PREARM_BIT, step.window_s)
        self._settle(0.5)
        return {"ready": m is not None}, {"wall_s": round(time.monotonic() - t0, 1)}

    def run(self, step: Step) -> dict[str, Any]:
        self.texts.clear()
        action: Callable[[Step], tuple[dict[str, Any], dict[str, Any]]] = getattr(self, step.action)
        observed, info = action(step)
        self._settle(0.1)
        if self.texts and "texts" not in info:
            info["texts"] = list(self.texts)
        return {"step": step.as_json(), "observed": observed, "info": info}


def run_scenario(client: MavClient, autopilot: str, log: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    runner = Runner(client, autopilot)
    out = []
    for step in scenario(autopilot):
        result = runner.run(step)
        if log is not None:
            log(f"{step.id}: {result['observed']}  {result['info']}")
        out.append(result)
    return out
