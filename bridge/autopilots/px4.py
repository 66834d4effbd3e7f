"""PX4 SITL with SIH physics: run directory, environment and ports.

Facts (../shared/sitl/README.md): ``bin/px4`` calls its modules through ``px4-<module>`` links beside it and
takes its working directory as the rootfs (``etc/`` = the ROMFS); ``-d`` runs it without a shell (it stays in
the foreground). ``PX4_SIM_MODEL=sihsim_quadx PX4_SIMULATOR=sihsim``, ``PX4_SIM_SPEED_FACTOR=K``; the start
script applies ``PX4_PARAM_<name>=<value>`` after the airframe. Instance N: API link sends to ``14540+N`` and
listens on ``14580+N``; GCS link sends to 14550 and listens on ``18570+N``. The shared copy's ``px4-*`` entries
are not links, so each run directory gets its own (``prepare_rundir``).
"""

from __future__ import annotations

import os
from pathlib import Path

from .plan import VehiclePlan

API_TARGET_PORT = 14540
API_LISTEN_PORT = 14580
GCS_TARGET_PORT = 14550
GCS_LISTEN_PORT = 18570


#: Streams PX4 sends on its API ("onboard" mode) and GCS links by default that neither the onboard module nor
#: the launcher reads: switched off (SET_MESSAGE_INTERVAL -1) once PX4 is ready. At a speed-up of 5 their
#: thousands of datagrams a second starved the onboard process of its HEARTBEATs on 2 shared cores.
UNUSED_STREAMS = (105, 31, 331, 141, 132, 83, 85, 36, 74, 230, 29, 241, 12901, 12904, 8, 411, 380, 436, 4, 65)


def api_ports(plan: VehiclePlan) -> tuple[int, int]:
    """(where PX4 sends, where it listens) of its API/offboard link."""
    return API_TARGET_PORT + plan.instance, API_LISTEN_PORT + plan.instance


def gcs_ports(plan: VehiclePlan) -> tuple[int, int]:
    return GCS_TARGET_PORT, GCS_LISTEN_PORT + plan.instance


def prepare_rundir(binary: Path, run_dir: Path) -> Path:
    """``run_dir/bin`` with ``px4`` (a link to ``binary``) and a ``px4-<module>`` link per module beside it,
    ``run_dir/rootfs/etc`` linking the ROMFS. Returns the rootfs (PX4's working directory)."""
    bin_dir, rootfs = run_dir / "bin", run_dir / "rootfs"
    bin_dir.mkdir(parents=True, exist_ok=True)
    rootfs.mkdir(parents=True, exist_ok=True)
    _link(bin_dir / "px4", binary)
    for entry in binary.parent.iterdir():
        if entry.name == "px4-alias.sh":
            _link(bin_dir / entry.name, entry)
        elif entry.name.startswith("px4-"):
            _link(bin_dir / entry.name, Path("px4"))
    _link(rootfs / "etc", binary.parent.parent / "etc")
    return rootfs


def _link(path: Path, target: Path) -> None:
    if path.is_symlink() or path.exists():
        if path.is_symlink() and os.readlink(path) == str(target):
            return
        path.unlink()
    path.symlink_to(target)


def command(run_dir: Path, plan: VehiclePlan) -> list[str]:
    return [str(run_dir / "bin" / "px4"), "-i", str(plan.instance), "-d"]


def environment(plan: VehiclePlan, base: dict[str, str]) -> dict[str, str]:
    env = {k: v for k, v in base.items() if not k.startswith("PX4_")}
    env |= {"PX4_SIM_MODEL": "sihsim_quadx", "PX4_SIMULATOR": "sihsim",
            "PX4_SIM_SPEED_FACTOR": f"{plan.speedup:g}"}
    for name, value in plan.params:
        # integral values as integers: PX4's `param set` reads an INT32 parameter with strtol
        env[f"PX4_PARAM_{name}"] = str(int(value)) if float(value).is_integer() else repr(float(value))
    return env
