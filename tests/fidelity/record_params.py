"""Record each real autopilot's full parameter table into simvehicle/data/ (issue #16, deliverable 2).

    python -m tests.fidelity.record_params [--autopilot px4|arducopter|both] [--workdir DIR] [--out DIR]

PX4: the metadata that ships with the build (``px4/etc/extras/parameters.json.xz``: type, default, min/max,
units, reboot-required) joined with what a running SIH (sihsim_quadx, fresh rootfs) serves over
PARAM_REQUEST_LIST: the set of names, their index, wire type and value as booted (the airframe changes some
defaults). ArduCopter: PARAM_REQUEST_LIST from a running SITL (``--model +``, ``--defaults copter.parm``,
wiped storage): names, wire types, values as booted; ranges/units from the @Param documentation comments in
the ArduPilot source at the SITL's commit (``--ardupilot-src DIR`` or ``--ardupilot-git REPO``), else none.

Runs as root: it re-runs itself in private namespaces (see tests/fidelity/sitl.py).
"""

from __future__ import annotations

import argparse
import gzip
import json
import lzma
import math
import struct
import sys
import time
from pathlib import Path
from typing import Any

from tests.fidelity import apparams, sitl
from tests.fidelity.mav import MavClient

REPO = Path(__file__).resolve().parents[2]
DATA_DIR = REPO / "simvehicle" / "data"
PX4_METADATA = sitl.PX4_BIN.parent.parent / "etc" / "extras" / "parameters.json.xz"
WIRE_TYPES = {1: "UINT8", 2: "INT8", 3: "UINT16", 4: "INT16", 5: "UINT32", 6: "INT32", 7: "UINT64", 8: "INT64",
              9: "REAL32", 10: "REAL64"}
PX4_TYPE_TO_WIRE = {"Int32": 6, "Float": 9}
AP_COMMIT = "90700977c553"  # the commit the ArduCopter SITL was built from (../shared/sitl/README.md)
DEFAULT_AP_GIT = Path("/work/.mirror/blitzy-public-samples+ardupilot-blitzy/repo")


def _param_id(msg: Any) -> str:
    raw = msg.param_id
    return raw.decode(errors="replace") if isinstance(raw, bytes) else str(raw)


def _value_bits(msg: Any) -> bytes:
    """The 4 payload bytes of param_value exactly as sent (a NaN payload must not go through a double)."""
    buf = bytes(msg.get_msgbuf() or b"")
    if buf[:1] == b"\xfd":  # MAVLink 2: a 10-byte header, then param_value first in the payload
        return buf[10:14].ljust(4, b"\0")
    return struct.pack("<f", msg.param_value)


def fetch_param_list(c: MavClient, idle_timeout_s: float = 3.0, rounds: int = 5) -> list[dict[str, Any]]:
    """Every parameter a vehicle serves: PARAM_REQUEST_LIST, then PARAM_REQUEST_READ by index for gaps."""
    got: dict[int, dict[str, Any]] = {}
    count: int | None = None

    def take(msg: Any) -> None:
        nonlocal count
        count = int(msg.param_count)
        if msg.param_index >= 0xFFFF:  # a notification of a changed value, not a list entry
            return
        got[int(msg.param_index)] = {"name": _param_id(msg), "index": int(msg.param_index),
                                     "wire_type": int(msg.param_type), "bits": _value_bits(msg),
                                     "float": float(msg.param_value)}

    c.mav.param_request_list_send(c.target_system, c.target_component)
    last = time.monotonic()
    while time.monotonic() - last < idle_timeout_s and (count is None or len(got) < count):
        msg = c.recv_one(0.5)
        if msg is not None and msg.get_type() == "PARAM_VALUE":
            take(msg)
            last = time.monotonic()
    for _ in range(rounds):
        if count is None or len(got) >= count:
            break
        for index in sorted(set(range(count)) - set(got)):
            c.mav.param_request_read_send(c.target_system, c.target_component, b"", index)
            def is_entry(m: Any, i: int = index) -> bool:
                return bool(m.get_type() == "PARAM_VALUE" and m.param_index == i)

            msg, _ = c.wait(is_entry, 1.0)
            if msg is not None:
                take(msg)
    if count is None or len(got) != count:
        raise RuntimeError(f"parameter list incomplete: {len(got)} of {count}")
    return [got[i] for i in range(count)]


def _decode(entry: dict[str, Any], bytewise: bool) -> float | int:
    """The parameter's value: PX4 sends integers byte-wise (int32 bits in the float), ArduPilot C-cast."""
    if entry["wire_type"] == 9:
        value = struct.unpack("<f", entry["bits"])[0]
        return value if math.isfinite(value) else float(entry["float"])
    if bytewise:
        return int(struct.unpack("<i", entry["bits"])[0])
    return int(round(entry["float"]))


def _wait_heartbeat(c: MavClient, timeout_s: float) -> Any:
    msg, _ = c.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1, timeout_s)
    if msg is None:
        raise RuntimeError("no autopilot heartbeat")
    return msg


def _version(c: MavClient) -> str:
    c.mav.command_long_send(c.target_system, c.target_component, 512, 0, 148, 0, 0, 0, 0, 0, 0)
    msg, _ = c.wait(lambda m: m.get_type() == "AUTOPILOT_VERSION", 5.0)
    if msg is None:
        return "unknown"
    sw = int(msg.flight_sw_version)
    return f"{sw >> 24}.{(sw >> 16) & 0xFF}.{(sw >> 8) & 0xFF} (type {sw & 0xFF}, flight_sw_version 0x{sw:08x})"


def record_px4(workdir: Path) -> dict[str, Any]:
    meta_doc = json.loads(lzma.decompress(PX4_METADATA.read_bytes()))
    meta = {p["name"]: p for p in meta_doc["parameters"]}
    with sitl.px4_sih(workdir) as run:
        c = MavClient(run.url)
        _wait_heartbeat(c, 30)
        version = _version(c)
        served = fetch_param_list(c)
        c.close()
    params = []
    problems = []
    for e in served:
        m = meta.get(e["name"])
        rec: dict[str, Any] = {"name": e["name"], "index": e["index"], "wire_type": e["wire_type"],
                               "value": _decode(e, bytewise=True)}
        if m is None:
            problems.append(f"{e['name']}: served but not in parameters.json")
        else:
            if PX4_TYPE_TO_WIRE.get(m["type"]) != e["wire_type"]:
                problems.append(f"{e['name']}: metadata type {m['type']} but wire type {e['wire_type']}")
            rec["default"] = m.get("default")
            for src, dst in (("min", "min"), ("max", "max"), ("units", "units"), ("shortDesc", "desc")):
                if src in m:
                    rec[dst] = m[src]
            if m.get("rebootRequired"):
                rec["reboot_required"] = True
            if m.get("volatile"):
                rec["volatile"] = True
            if "values" in m:
                rec["values"] = sorted(int(v["value"]) for v in m["values"])
            if "bitmask" in m:
                rec["bitmask_bits"] = sorted(int(b["index"]) for b in m["bitmask"])
        params.append(rec)
    return {"autopilot": "PX4", "version": version, "encoding": "bytewise",
            "source": {"sitl": "px4_sitl_default, PX4_SIM_MODEL=sihsim_quadx, fresh rootfs, PARAM_REQUEST_LIST",
                       "metadata": "px4/etc/extras/parameters.json.xz", "metadata_total": len(meta),
                       "metadata_problems": problems},
            "params": params}


def record_arducopter(workdir: Path, read: apparams.Reader | None) -> dict[str, Any]:
    docs = apparams.param_docs(read) if read is not None else {}
    with sitl.arducopter(workdir, speedup=1.0) as run:  # at 1x, so SIM_SPEEDUP is served as its default
        c = MavClient(run.url)
        _wait_heartbeat(c, 30)
        c.drain(5.0)  # every subsystem has registered its parameters
        version = _version(c)
        served = fetch_param_list(c)
        c.close()
    params = []
    for e in served:
        rec: dict[str, Any] = {"name": e["name"], "index": e["index"], "wire_type": e["wire_type"],
                               "value": _decode(e, bytewise=False)}
        rec.update(docs.get(e["name"], {}))
        params.append(rec)
    documented = sum(1 for p in params if p["name"] in docs)
    return {"autopilot": "ArduCopter", "version": version, "encoding": "c_cast",
            "source": {"sitl": "arducopter --model + --defaults copter.parm -w, PARAM_REQUEST_LIST",
                       "docs": f"@Param comments of the ArduPilot source at {AP_COMMIT}"
                       if docs else "none", "documented": documented},
            "params": params}


def write_table(doc: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(doc, separators=(",", ":"), sort_keys=True, allow_nan=False)
    path.write_bytes(gzip.compress(text.encode(), compresslevel=9, mtime=0))


def _summary(doc: dict[str, Any]) -> str:
    by_type: dict[str, int] = {}
    for p in doc["params"]:
        by_type[WIRE_TYPES.get(p["wire_type"], str(p["wire_type"]))] = by_type.get(
            WIRE_TYPES.get(p["wire_type"], str(p["wire_type"])), 0) + 1
    return f"{doc['autopilot']} {doc['version']}: {len(doc['params'])} parameters {by_type}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--autopilot", choices=("px4", "arducopter", "both"), default="both")
    ap.add_argument("--workdir", type=Path, default=Path("/var/tmp/skybid-fidelity"))
    ap.add_argument("--out", type=Path, default=DATA_DIR)
    ap.add_argument("--ardupilot-src", type=Path, default=None,
                    help="an ArduPilot source tree (for @Param ranges/units)")
    ap.add_argument("--ardupilot-git", type=Path, default=DEFAULT_AP_GIT,
                    help=f"or a git repository holding commit {AP_COMMIT} (default: the fetched mirror)")
    args = ap.parse_args(argv)
    sitl.outside_tmp(args.workdir, args.out)
    if not sitl.in_private_namespace():
        return sitl.reexec_in_private_namespace("tests.fidelity.record_params", sys.argv[1:] if argv is None else argv)
    sitl.setup_private_namespace()
    if args.autopilot in ("px4", "both"):
        doc = record_px4(args.workdir)
        write_table(doc, args.out / "px4_params.json.gz")
        print(_summary(doc), *doc["source"]["metadata_problems"], sep="\n  ")
    if args.autopilot in ("arducopter", "both"):
        read = (apparams.dir_reader(args.ardupilot_src) if args.ardupilot_src is not None
                else apparams.git_reader(args.ardupilot_git, AP_COMMIT) if args.ardupilot_git.exists() else None)
        doc = record_arducopter(args.workdir, read)
        write_table(doc, args.out / "arducopter_params.json.gz")
        print(_summary(doc), f"documented: {doc['source']['documented']}", sep="\n  ")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
