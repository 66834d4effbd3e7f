"""What ``skybid bridge`` and ``skybid status`` share on the command line: the zenoh arguments, the config they
give, and an event loop that runs a main coroutine until SIGINT/SIGTERM (adapters)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import sys
from pathlib import Path
from typing import Any


def add_zenoh_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mission", required=True, metavar="ID",
                   help="mission id on the bus (skybid run writes it to OUT/mesh.json)")
    p.add_argument("--zenoh", type=Path, metavar="FILE", help="zenoh config (json5); default: a loopback peer")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="PORT|LOCATOR",
                   help="peer to dial (repeatable) when no --zenoh file is given")
    p.add_argument("--zenoh-listen", type=int, default=0, metavar="PORT", help="loopback port to listen on (0: any)")
    p.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])


def zenoh_config_of(args: argparse.Namespace) -> Any:
    from onboard.gossip.zenoh_config import load_config, loopback_config

    if args.zenoh:
        return load_config(args.zenoh)
    return loopback_config(listen_port=args.zenoh_listen,
                           connect=[int(c) if c.isdigit() else c for c in args.zenoh_connect])


def run_until_stopped(main: Any, args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    loop = asyncio.new_event_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, stop.set)
    try:
        code: int = loop.run_until_complete(main(args, stop))
        return code
    finally:
        loop.close()
