"""A minimal external 100 Hz controller for benchmarks: one process, one UDP socket per vehicle.

Arms each vehicle (PX4 flavour), switches it to OFFBOARD and answers every LOCAL_POSITION_NED with an
acceleration setpoint (a PD law towards a hover point) stamped with that sample's time_boot_ms, which is what
paces a lockstep world. Prints one JSON line when done.
"""

from __future__ import annotations

import argparse
import json
import selectors
import socket
import time

from skybid.mavcodec import MavCodec

ACC_YAW_MASK = 0b0000_1000_0011_1111  # ignore position and velocity and yaw rate; use acceleration + yaw


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("ports_file")
    ap.add_argument("--sim-seconds", type=float, default=30.0)
    ap.add_argument("--spin-us", type=float, default=0.0, help="busy-poll this long before sleeping in select")
    args = ap.parse_args()
    with open(args.ports_file) as f:
        vehicles = json.load(f)["vehicles"]
    sel = selectors.DefaultSelector()
    links = []
    for v in vehicles:
        host, port = v["udp"].rsplit(":", 1)
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.connect((host, int(port)))
        s.setblocking(False)
        codec = MavCodec(v["sysid"], 191)
        link = {"sock": s, "codec": codec, "sysid": v["sysid"], "armed": False, "t0": None, "t": 0, "answers": 0,
                "hold": None}
        sel.register(s, selectors.EVENT_READ, link)
        s.send(codec.encode(codec.mav.heartbeat_encode(18, 8, 0, 0, 0, 3)))
        s.send(codec.encode(codec.mav.command_long_encode(v["sysid"], 1, 511, 0, 32, 10_000, 0, 0, 0, 0, 0)))
        links.append(link)
    wall0 = None
    done = 0
    spin_s = args.spin_us * 1e-6
    last_rx = time.perf_counter()
    while done < len(links):
        events = sel.select(timeout=0.0 if time.perf_counter() - last_rx < spin_s else 5.0)
        if events:
            last_rx = time.perf_counter()
        for key, _ in events:
            link = key.data
            s, codec = link["sock"], link["codec"]
            while True:
                try:
                    data = s.recv(65536)
                except BlockingIOError:
                    break
                for m in codec.receive_datagram(data):
                    if m.get_msgId() != 32:
                        continue
                    t = m.time_boot_ms
                    if not link["armed"] and t >= 2100:
                        sysid = link["sysid"]
                        s.send(codec.encode(codec.mav.command_long_encode(sysid, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)))
                        s.send(codec.encode(codec.mav.command_long_encode(sysid, 1, 176, 0, 129, 6, 0, 0, 0, 0, 0)))
                        link["armed"] = True
                        link["t0"] = t
                        if wall0 is None:
                            wall0 = time.perf_counter()
                    # PD towards 5 m above the vehicle's start (NED z = -5), acceleration setpoint in NED.
                    if link["hold"] is None:
                        link["hold"] = (m.x, m.y)
                    hx, hy = link["hold"]
                    ax = -1.0 * (m.x - hx) - 1.8 * m.vx
                    ay = -1.0 * (m.y - hy) - 1.8 * m.vy
                    az = -1.0 * (m.z + 5.0) - 1.8 * m.vz
                    s.send(codec.encode(codec.mav.set_position_target_local_ned_encode(
                        t, link["sysid"], 1, 1, ACC_YAW_MASK, 0, 0, 0, 0, 0, 0, ax, ay, az, 0.0, 0.0)))
                    link["answers"] += 1
                    link["t"] = t
                    if link["t0"] is not None and t - link["t0"] >= args.sim_seconds * 1000 and not link.get("done"):
                        link["done"] = True
                        done += 1
    wall = time.perf_counter() - (wall0 or time.perf_counter())
    sim = min(link["t"] - link["t0"] for link in links) / 1000
    print(json.dumps({"vehicles": len(links), "sim_s": sim, "wall_s": wall, "rtf": sim / wall,
                      "answers": sum(link["answers"] for link in links)}))


if __name__ == "__main__":
    main()
