"""ArduCopter SITL (built-in ``+`` physics): start command, parameter file and ports (pure: no I/O but the
parameter file's text).

Facts (../shared/sitl/README.md): SERIAL0 is a TCP server on ``5760 + 10·I`` (the onboard link), SERIAL1 on
``5762 + 10·I`` (the launcher's ground link); ``--sysid``, ``--home lat,lon,alt,yaw``, ``--speedup K``, ``-w``
wipes stored parameters; SERIAL0 waits for a client before booting unless ``--serial0 tcp:0``;
``--defaults`` takes a comma-separated list of parameter files. It writes
``eeprom.bin``, ``logs/`` and ``terrain/`` in its working directory: the run directory.
"""

from __future__ import annotations

from pathlib import Path

from .plan import VehiclePlan

SERIAL0_PORT = 5760
SERIAL1_PORT = 5762
PARAM_FILE = "skybid.parm"


def onboard_port(plan: VehiclePlan) -> int:
    return SERIAL0_PORT + 10 * plan.instance


def ground_port(plan: VehiclePlan) -> int:
    return SERIAL1_PORT + 10 * plan.instance


def param_file_text(plan: VehiclePlan) -> str:
    return "".join(f"{name} {value:g}\n" for name, value in plan.params)


def command(binary: Path, plan: VehiclePlan, run_dir: Path) -> list[str]:
    defaults = [str(p) for p in (binary.parent / "copter.parm",) if p.exists()] + [str(run_dir / PARAM_FILE)]
    home = f"{plan.home_lat_deg:.8f},{plan.home_lon_deg:.8f},{plan.home_alt_amsl_m:.3f},{plan.yaw_deg:g}"
    return [str(binary), "--model", "+", "--speedup", f"{plan.speedup:g}", "--defaults", ",".join(defaults),
            # SERIAL0 without ":wait": by default the autopilot does not boot until someone connects to it
            "--serial0", "tcp:0", "-I", str(plan.instance), "--sysid", str(plan.drone_id), "--home", home, "-w"]
