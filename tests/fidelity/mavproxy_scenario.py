"""The scripted MAVProxy session of the differential suite (issue #16, deliverable 1, MAVProxy side).

MAVProxy (the interactive ground station, commands on stdin as an operator types them) is run against a
vehicle: the real ArduCopter or PX4 SITL (``record_mavproxy.py`` writes the fixtures) or skybid's flavour
(``test_mavproxy_alike.py`` compares). The session is one fixed list of steps; a step types one command (or
none), reads what MAVProxy prints for a window of **vehicle** seconds (divided by the speed-up: MAVProxy's own
timers run on the wall clock, the vehicles' answers and heartbeats on vehicle time), and keeps:

* ``observed``: what MAVProxy printed, line by line, with the vehicle's STATUSTEXTs (``AP:`` lines, kept in
  ``info``) and asynchronous status noise taken out, and what naturally varies (counters, times, the sysid,
  byte counts, waypoint request times) normalised; compared exactly;
* ``info``: the STATUSTEXTs and dropped lines of the step, for a human; never compared.

A step may end early once a line matches its ``until`` (then ``settle_s`` more, so the heartbeat-driven
``Mode X`` / ``ARMED`` lines that follow an ACK land in the same step), and may repeat its command every
``repeat_s`` until then (``arm throttle`` until the vehicle is ready: how many tries it took is info).
"""

from __future__ import annotations

import os
import queue
import re
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

HOME_LAT, HOME_LON, HOME_ALT = 47.397742, 8.545594, 488.0
# Floors in wall seconds under a step's window and settle time (vehicle seconds / speed-up): MAVProxy prints
# from its own thread, and on a loaded machine an answer can take a few hundred milliseconds to show.
MIN_WINDOW_WALL_S, MIN_SETTLE_WALL_S = 0.5, 0.3


@dataclass(frozen=True)
class Step:
    id: str
    command: str  # typed as is ("" types nothing); {mission} is the waypoint file's path
    window_s: float  # vehicle seconds to read MAVProxy's output
    until: str | None = None  # regex on a printed line that ends the step early (after settle_s)
    settle_s: float = 2.5  # vehicle seconds read after ``until`` matched
    repeat_s: float | None = None  # type the command again every repeat_s vehicle seconds until ``until``
    keep_from: str | None = None  # regex: lines before the first match are info (e.g. a SITL's console banner)
    note: str = ""

    def as_json(self) -> dict[str, Any]:
        return asdict(self)


def mission_file(path: Path) -> Path:
    """A QGC WPL 110 file as MAVProxy saves one: home, take-off to 10 m, a waypoint 22 m north, land."""
    rows = [(0, 1, 0, 16, HOME_LAT, HOME_LON, HOME_ALT), (1, 0, 3, 22, HOME_LAT, HOME_LON, 10.0),
            (2, 0, 3, 16, HOME_LAT + 2e-4, HOME_LON, 10.0), (3, 0, 3, 21, HOME_LAT + 2e-4, HOME_LON, 0.0)]
    lines = ["QGC WPL 110"] + [f"{s}\t{cur}\t{fr}\t{cmd}\t0\t0\t0\t0\t{lat:.7f}\t{lon:.7f}\t{alt:f}\t1"
                               for s, cur, fr, cmd, lat, lon, alt in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def scenario(autopilot: str) -> list[Step]:
    """The session for ``autopilot`` ("px4" or "ardupilot"). Commands differ only where an operator types
    different ones: MAVProxy 1.8.75 cannot set a PX4 mode by name (pymavlink's PX4 mode table gives it a tuple,
    "required argument is not a float"), so PX4 modes go through ``long DO_SET_MODE`` and its take-off through
    ``long NAV_TAKEOFF`` (see below)."""
    ap = autopilot == "ardupilot"
    hold_name = "GUIDED" if ap else "LOITER"  # MAVProxy's name for PX4 AUTO.LOITER (Hold)
    hold = "mode GUIDED" if ap else "long DO_SET_MODE 1 4 3"
    land = "mode LAND" if ap else "long NAV_LAND"
    rtl = "mode RTL" if ap else "long NAV_RETURN_TO_LAUNCH"
    # PX4: NAV_TAKEOFF's param7 is AMSL (SIH's home is 489.4 m) and MAVProxy's ``takeoff`` sends param5/6 (lat,
    # lon) as 0, which PX4 does not fly (kept as a step of its own at the end); so through ``long``, as MAVSDK does.
    px4_takeoff_alt = f"{HOME_ALT + 1.4 + 5:g}"
    takeoff = "takeoff 5" if ap else f"long NAV_TAKEOFF 0 0 0 nan nan nan {px4_takeoff_alt}"
    speed_param = "WPNAV_SPEED" if ap else "MPC_XY_VEL_MAX"
    speed_value = "600" if ap else "10.5"
    int_param = "LAND_SPEED" if ap else "COM_ARM_MAG_ANG"
    family = "WPNAV_*" if ap else "MPC_XY_*"
    armed = r"^ARMED$"
    disarmed = r"^DISARMED$"
    # Windows are vehicle seconds divided by the speed-up the autopilot is asked for; a loaded ArduCopter SITL
    # falls behind its --speedup, so its steps that end on a line get room to spare.
    landing_s, rtl_s = (600.0, 900.0) if ap else (150.0, 200.0)
    steps = [
        Step("detect", "", 30.0, until=r"^Detected vehicle", settle_s=0.3, keep_from=r"^Detected vehicle",
             note="MAVProxy's first lines about the vehicle (ArduPilot SITL's console banner on its TCP port "
                  "before the first HEARTBEAT is info)"),
        Step("arm_not_ready", "arm throttle", 0.6, note="right after the first HEARTBEAT: pre-arm checks failing"),
        Step("param_download", "", 30.0, until=r"^Received \d+ parameters", settle_s=0.2,
             note="MAVProxy fetches the whole table at connection (FTP module not loaded: PARAM_REQUEST_LIST)"),
        Step("mode_list", "mode", 1.0),
        Step("request_available_modes", "long REQUEST_MESSAGE 435 0", 1.0,
             note="AVAILABLE_MODES (MAVProxy's dialect has no decoder for it: only the ACK is printed)"),
    ]
    if ap:  # PX4 boots in Hold, a position mode, and is ready 3 s after its first HEARTBEAT
        steps += [
            Step("mode_hold_before_ready", hold, 3.0, until=rf"^Mode {hold_name}", settle_s=0.2,
                 note="after the parameters: while it initialises (~3 s) ArduCopter leaves DO_SET_MODE unanswered"),
            Step("arm_in_position_mode_not_ready", "arm throttle", 1.0,
                 note="ArduCopter: GUIDED needs a position estimate to arm (about 40 s after boot)"),
        ]
    steps += [
        Step("param_show", f"param show {speed_param}", 1.0),
        Step("param_set", f"param set {speed_param} {speed_value}", 2.0),
        Step("param_show_after_set", f"param show {speed_param}", 1.0),
        Step("param_set_int_fraction", f"param set {int_param} 1.5", 2.0,
             note="a fractional value for an integer parameter"),
        Step("param_show_int_after_fraction", f"param show {int_param}", 1.0),
        Step("param_set_unknown", "param set NO_SUCH_PARAM 1", 2.0),
        Step("param_set_not_a_number", f"param set {int_param} abc", 2.0),
        Step("param_show_family", f"param show {family}", 1.0),
        Step("wp_load", "wp load {mission}", 5.0, until=r"^Sent all \d+ waypoints", settle_s=1.0),
        Step("wp_list", "wp list", 3.0),
        Step("wp_clear", "wp clear", 3.0, note="right after a download (PX4 may still be busy with it)"),
        Step("wp_list_after_clear", "wp list", 3.0),
        Step("heartbeat_before_ready", "status HEARTBEAT", 1.0),
        Step("wait_ready", "arm throttle", 90.0, until=armed, settle_s=0.5, repeat_s=2.0,
             note="typed every 2 s until the vehicle arms (in the hold mode entered above)"),
        Step("heartbeat_armed", "status HEARTBEAT", 1.0),
    ]
    steps += [
        Step("takeoff", takeoff, 15.0),
        Step("land", land, 3.0, until=r"^Mode LAND", settle_s=0.2),
        Step("auto_disarm_after_land", "", landing_s, until=disarmed, settle_s=2.0),
        Step("mode_after_land", "status HEARTBEAT", 1.0),
        Step("mode_back", hold, 2.5, until=rf"^Mode {hold_name}", settle_s=0.2),
        Step("arm_again", "arm throttle", 3.0, until=armed, settle_s=0.2),
        Step("takeoff_again", takeoff, 15.0),
        Step("rtl", rtl, 3.0, until=r"^Mode RTL", settle_s=0.2),
        Step("auto_disarm_after_rtl", "", rtl_s, until=disarmed, settle_s=2.0),
        Step("link", "link", 1.0),
    ]
    if not ap:
        steps += [
            Step("arm_for_mavproxy_takeoff", "arm throttle", 3.0, until=armed, settle_s=0.2),
            Step("mavproxy_takeoff_command", f"takeoff {px4_takeoff_alt}", 3.0,
                 note="MAVProxy's own take-off command: param5/6 = 0"),
            Step("auto_disarm_after_mavproxy_takeoff", "", 30.0, until=disarmed, settle_s=2.0),
        ]
    return steps


# -- normalising MAVProxy's output ---------------------------------------------------------------------------

_PROMPT = re.compile(r"^(?:[A-Za-z0-9_.]+> ?)+")
# Printed by MAVProxy on its own timers or on telemetry, at times that depend on the machine and the speed-up:
# never compared (they stay in info).
_NOISE_PATTERNS = [re.compile(p) for p in (
    r"^Flight battery \d+ percent", r"^GPS lock at", r"Init Gyro", r"^\*+$", r"^height \d",
    r"^APM: ", r"^Note: ", r"^Connect ", r"^Waiting for heartbeat", r"^Log Directory", r"^Telemetry log",
    r"^no link", r"^link \d+ down", r"^link \d+ OK$", r"^Loaded module", r"^Unknown command", r"^FTP",
    r"^Received \d+ parameters \(ftp\)", r"^Autosaving", r"^Signing", r"^unknown command",
    r"^Waypoint \d+$", r"^WP \d+$", r"^Reached waypoint", r"^Requested \d+ param", r"^fence",
    r"^rally", r"^no fence", r"^Fence", r"^Rally",
)]
_SUBS: list[tuple[re.Pattern[str], str | Callable[[re.Match[str]], str]]] = [
    (re.compile(r"^Detected vehicle \d+:(\d+) on link \d+"), r"Detected vehicle SYSID:\1 on link 0"),
    (re.compile(r"^Loaded (\d+) waypoints in [\d.]+s$"), r"Loaded \1 waypoints in Ts"),
    # a waypoint row of ``wp list``: the altitude to whole metres (the real ArduCopter's home altitude is its
    # simulated GPS's, 488.1 m for a 488 m home)
    (re.compile(r"^(\d+ \d+ -?[\d.]+ -?[\d.]+ )(-?[\d.]+)( p1=)"),
     lambda m: f"{m.group(1)}{round(float(m.group(2)))}{m.group(3)}"),
    (re.compile(r"^\d+: HEARTBEAT "), "HEARTBEAT "),
    (re.compile(r"^link (\d+) OK \(.*\)$"), r"link \1 OK"),
    (re.compile(r"t=\d+ now=\S+"), "t=T now=T"),
    (re.compile(r"^Requesting (\d+) waypoints.*"), r"Requesting \1 waypoints"),
]


def normalise(line: str) -> tuple[str, str] | None:
    """``(kind, text)`` of one printed line: kind "statustext", "noise" or "answer"; None for blank lines."""
    text = _PROMPT.sub("", line.rstrip()).strip()
    if not text:
        return None
    if text.startswith("AP: "):
        return "statustext", text[4:]
    for pat in _NOISE_PATTERNS:
        if pat.search(text):
            return "noise", text
    for pat, repl in _SUBS:
        text = pat.sub(repl, text)
    return "answer", text


# -- running -------------------------------------------------------------------------------------------------

class MavproxySession:
    """One interactive MAVProxy process on ``url``: type lines, read what it prints (a reader thread)."""

    def __init__(self, url: str, target_system: int, workdir: Path) -> None:
        workdir.mkdir(parents=True, exist_ok=True)
        # FTP is left out of the modules: the real autopilots claim it and skybid does not (docs/fidelity.md),
        # so with it MAVProxy would fetch parameters by different protocols; this way both use PARAM_VALUE.
        cmd = [sys.executable, "-m", "MAVProxy.mavproxy", f"--master={url}", "--no-state", "--source-system=245",
               f"--target-system={target_system}", f"--state-basedir={workdir}",
               "--default-modules=link,param,wp,arm,mode,cmdlong,misc"]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     cwd=workdir, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.lines: queue.Queue[str | None] = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for raw in self.proc.stdout:
            self.lines.put(raw.decode(errors="replace"))
        self.lines.put(None)

    def type(self, command: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(command.encode() + b"\n")
        self.proc.stdin.flush()

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait()
        self._reader.join(5)
        for pipe in (self.proc.stdin, self.proc.stdout):
            if pipe is not None:
                pipe.close()


def run_step(s: MavproxySession, step: Step, speedup: float, mission: Path) -> dict[str, Any]:
    until = re.compile(step.until) if step.until else None
    command = step.command.replace("{mission}", str(mission))
    t0 = time.monotonic()
    deadline = t0 + max(step.window_s / speedup, MIN_WINDOW_WALL_S)
    next_type = t0
    answers: list[str] = []
    raw: list[str] = []  # every line as printed (prompts stripped), so a fixture can be normalised again
    texts: list[str] = []
    noise: list[str] = []
    tries = 0
    matched_at: float | None = None
    while (now := time.monotonic()) < deadline:
        if command and matched_at is None and now >= next_type and (tries == 0 or step.repeat_s is not None):
            s.type(command)
            tries += 1
            next_type = now + (step.repeat_s or 0.0) / speedup
        try:
            line = s.lines.get(timeout=max(0.01, min(deadline, next_type if step.repeat_s else deadline) - now))
        except queue.Empty:
            continue
        if line is None:
            break
        got = normalise(line)
        if got is None:
            continue
        raw.append(_PROMPT.sub("", line.rstrip()).strip())
        kind, text = got
        text = text.replace(str(mission), "{mission}")
        if kind == "statustext":
            texts.append(text)
        elif kind == "noise":
            noise.append(text)
        else:
            if step.repeat_s is not None and matched_at is None:
                answers[:] = [text]  # only the answer to the try that worked
            else:
                answers.append(text)
        if until is not None and matched_at is None and until.search(text):
            matched_at = time.monotonic()
            deadline = min(deadline, matched_at + max(step.settle_s / speedup, MIN_SETTLE_WALL_S))
    banner: list[str] = []
    if step.keep_from is not None:
        first = next((i for i, a in enumerate(answers) if re.search(step.keep_from, a)), len(answers))
        banner, answers = answers[:first], answers[first:]
    observed: dict[str, Any] = {"lines": answers}
    if until is not None:
        observed["until_seen"] = matched_at is not None
    info: dict[str, Any] = {"statustexts": texts, "noise": noise, "banner": banner, "raw": raw, "tries": tries,
                            "wall_s": round(time.monotonic() - t0, 2)}
    return {"step": step.as_json(), "observed": observed, "info": info}


def run_scenario(url: str, autopilot: str, target_system: int, speedup: float, workdir: Path,
                 log: Callable[[str], None] = lambda _line: None) -> list[dict[str, Any]]:
    """Run every step of ``scenario(autopilot)`` in one MAVProxy session; the outcome per step."""
    workdir.mkdir(parents=True, exist_ok=True)
    mission = mission_file(workdir / "mission.txt")
    session = MavproxySession(url, target_system, workdir)
    out: list[dict[str, Any]] = []
    try:
        for step in scenario(autopilot):
            r = run_step(session, step, speedup, mission)
            log(f"{step.id}: {r['observed']} {r['info']['statustexts']}")
            out.append(r)
    finally:
        session.close()
    return out
