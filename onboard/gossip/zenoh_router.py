"""A zenoh router in a Python process, for fleets whose drones run in client mode (adapter: one session).

    python -m onboard.gossip.zenoh_router [--listen tcp/0.0.0.0:7447]... [--connect tcp/10.0.0.2:7447]...
                                   [--config ROUTER.json5] [--ports-file FILE]

It opens one session in ``mode: "router"`` (``onboard.gossip.zenoh_config.router_config``: explicit endpoints,
multicast off), prints one JSON line ``{"event": "ready", "locators": [...]}`` with the endpoints it really
listens on (port 0 picks a free one; ``--ports-file`` gets the same document, written atomically), and routes
until SIGTERM or SIGINT, then closes the session and exits 0. ``--connect`` links it to other routers (a
router mesh for fleets spread over several networks). ``--config`` uses a json5 file instead (e.g. one from
``secure_router_config``: user/password and the fleet's access control); ``--listen``/``--connect`` are then
not allowed. ``zenohd`` (the Rust router) does the same job; this one needs nothing beyond the Python
package every drone already has. See docs/zenoh.md ("Router-based fleets").
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from onboard.gossip.zenoh_config import ZenohConfigError, listening_locators, load_config, router_config, to_zenoh

__all__ = ["main"]


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)  # a reader never sees half a file


def _config(args: argparse.Namespace) -> Any:
    if args.config is not None:
        if args.listen or args.connect:
            raise ZenohConfigError("--config excludes --listen and --connect (put them in the file)")
        return load_config(args.config)
    cfg = router_config(listen=args.listen or ["tcp/0.0.0.0:7447"], connect=args.connect)
    cfg["adminspace"] = {"enabled": True}  # to read back the ports really bound
    return to_zenoh(cfg)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m onboard.gossip.zenoh_router", description=__doc__.split("\n\n")[0])
    p.add_argument("--listen", action="append", default=[], metavar="LOCATOR",
                   help="endpoint to listen on, e.g. tcp/10.0.0.1:7447 (repeatable; default tcp/0.0.0.0:7447)")
    p.add_argument("--connect", action="append", default=[], metavar="LOCATOR", help="another router to link to")
    p.add_argument("--config", type=Path, default=None, help="a json5 router config instead of the options")
    p.add_argument("--ports-file", type=Path, default=None, help="write {\"locators\": [...]} here once listening")
    args = p.parse_args(argv)
    import zenoh

    try:
        cfg = _config(args)
        session = zenoh.open(cfg)
    except (ZenohConfigError, zenoh.ZError) as exc:
        print(f"zenoh_router: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        locators = listening_locators(session)  # [] when a --config file leaves the admin space off
        doc = {"event": "ready", "zid": str(session.zid()), "locators": locators, "pid": os.getpid()}
        if args.ports_file is not None:
            _write_atomic(args.ports_file, json.dumps(doc))
        print(json.dumps(doc), flush=True)
        while not stop.wait(1.0):  # signals are handled between waits
            pass
    finally:
        session.close()  # type: ignore[no-untyped-call]
    return 0


if __name__ == "__main__":
    sys.exit(main())
