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
    p.add_argument("--zenoh-listen", type=int, default=None, metavar="PORT",
                   help="loopback port to listen on (0: any; default 0, with --fleet the keystore's listen endpoints)")
    p.add_argument("--fleet", type=Path, metavar="DIR",
                   help="fleet keystore (skybid fleet provision): join as ground station --ground-name with its "
                        "certificate, mTLS-only, the fleet's access control (docs/security.md). Not with --zenoh")
    p.add_argument("--ground-name", metavar="NAME",
                   help="with --fleet: which ground station of the keystore (default: its only one)")
    p.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])


def ground_cn_of(args: argparse.Namespace) -> str:
    """With ``--fleet``: the common name this ground station joins as (``--ground-name``, or the only one)."""
    from skybid.keystore import KeystoreError, ground_cn, load_fleet

    fleet = load_fleet(args.fleet)
    if args.ground_name is not None:
        name = ground_cn(args.ground_name)
    elif len(fleet.ground) == 1:
        name = ground_cn(fleet.ground[0])
    else:
        raise KeystoreError(f"{args.fleet} holds {len(fleet.ground)} ground stations "
                            f"({', '.join(fleet.ground) or 'none'}): pick one with --ground-name")
    fleet.node(name)  # a member, files present and owner-only
    return name


def zenoh_config_of(args: argparse.Namespace) -> Any:
    from onboard.gossip.zenoh_config import load_config, loopback_config

    connect = [int(c) if c.isdigit() else c for c in args.zenoh_connect]
    if args.fleet is not None:
        from onboard.gossip.zenoh_tls import node_config
        from skybid.keystore import load_fleet

        if args.zenoh is not None:
            raise ValueError("--fleet and --zenoh: the keystore makes the zenoh config, give one or the other")
        return node_config(load_fleet(args.fleet), ground_cn_of(args), listen_port=args.zenoh_listen,
                           connect=connect)
    if args.zenoh:
        return load_config(args.zenoh)
    return loopback_config(listen_port=args.zenoh_listen or 0, connect=connect)


def link_guard_of(args: argparse.Namespace) -> Any:
    """With ``--fleet``: a `LinkGuard` counting links from non-members (else None)."""
    if args.fleet is None:
        return None
    from onboard.gossip.zenoh_tls import LinkGuard
    from skybid.keystore import load_fleet

    return LinkGuard.for_fleet(load_fleet(args.fleet), ground_cn_of(args))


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
