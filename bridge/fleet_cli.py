"""``skybid fleet provision | rotate | revoke | show``: the fleet keystore's command line (docs/security.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DESCRIPTION = """\
Make and maintain a fleet keystore: a CA, one certificate and key per drone (CN drone<ID>) and per ground
station (CN ground-<NAME>) and for the fleet router, the zenoh configs (peer mesh with mTLS on every link, and
the router variant) with the access control that lets each node publish only under its own keys, and a MAVLink 2
signing key per vehicle. `skybid onboard --fleet DIR --id N`, `skybid bridge --fleet DIR` and
`skybid run --secure` take everything from it. Private files are owner-only (0600).
"""


def parse_ids(text: str) -> list[int]:
    """``1..4``, ``1,3,7`` or ``1..3,7`` → drone ids (sorted, unique)."""
    out: set[int] = set()
    for part in text.split(","):
        head, sep, tail = part.partition("..")
        try:
            lo, hi = (int(head), int(tail)) if sep else (int(part), int(part))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected ids like 1..4 or 1,3,7, got {text!r}") from None
        if lo > hi:
            raise argparse.ArgumentTypeError(f"empty range {part!r}")
        out.update(range(lo, hi + 1))
    return sorted(out)


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="fleet_command", metavar="ACTION", required=True)
    prov = sub.add_parser("provision", help="make a new fleet keystore in DIR")
    prov.add_argument("dir", type=Path, metavar="DIR")
    prov.add_argument("--drones", type=parse_ids, required=True, metavar="IDS", help="drone ids: 1..N, or 1,3,7")
    prov.add_argument("--ground", action="append", default=[], metavar="NAME",
                      help="a ground station (CN ground-NAME; repeatable)")
    prov.add_argument("--listen", action="append", default=[], metavar="LOCATOR",
                      help="listen endpoint of the written node configs (default tls/0.0.0.0:7447)")
    prov.add_argument("--connect", action="append", default=[], metavar="LOCATOR",
                      help="endpoint every node dials, e.g. the ground station's tls/10.0.0.1:7447 (repeatable)")
    prov.add_argument("--router", action="append", default=[], metavar="LOCATOR",
                      help="the fleet router's endpoint: also write every node's zenoh-client.json5 (repeatable)")
    prov.add_argument("--days", type=int, default=None, metavar="D", help="node certificate validity (default 365)")
    rot = sub.add_parser("rotate", help="a new key and certificate for one node (same CA)")
    rot.add_argument("dir", type=Path, metavar="DIR")
    rot.add_argument("node", metavar="NODE", help="drone id, drone<ID>, ground-<NAME> or router")
    rot.add_argument("--signing-key", action="store_true", help="a drone: also a new MAVLink 2 signing key")
    rev = sub.add_parser("revoke", help="take one node out of the fleet (re-issues the CA unless --keep-ca)")
    rev.add_argument("dir", type=Path, metavar="DIR")
    rev.add_argument("node", metavar="NODE", help="drone id, drone<ID> or ground-<NAME>")
    rev.add_argument("--keep-ca", action="store_true",
                     help="only take the name out of the access control (its certificate still opens links)")
    show = sub.add_parser("show", help="print the keystore's manifest and certificate expiry dates")
    show.add_argument("dir", type=Path, metavar="DIR")


def run_from_args(args: argparse.Namespace) -> int:
    from bridge import provision as prov
    from skybid.keystore import KeystoreError, parse_node

    try:
        if args.fleet_command == "provision":
            days = {} if args.days is None else {"node_days": args.days}
            fleet = prov.provision(args.dir, args.drones, args.ground, listen=args.listen or [prov.DEFAULT_LISTEN],
                                   connect=args.connect, routers=args.router, **days)
            print(f"fleet keystore {fleet.root}: drones {', '.join(map(str, fleet.drones))}; ground stations "
                  f"{', '.join(fleet.ground) or 'none'}. Keep ca/ca.key on this machine only (docs/security.md).")
        elif args.fleet_command == "rotate":
            cn = parse_node(args.node)
            fleet = prov.rotate(args.dir, cn, signing=args.signing_key)
            print(f"{cn}: new key and certificate in {fleet.node_dir(cn)}; deploy them to the node"
                  + ("; its vehicle needs the new signing key (SETUP_SIGNING)" if args.signing_key else ""))
        elif args.fleet_command == "revoke":
            cn = parse_node(args.node)
            fleet = prov.revoke(args.dir, cn, keep_ca=args.keep_ca)
            what = ("the access control of every node changed: deploy the new configs" if args.keep_ca else
                    f"new CA (generation {fleet.generation}): deploy ca/ca.pem and each node's cert.pem to every node")
            print(f"{cn} revoked; {what}")
        else:
            print(json.dumps(prov.describe(args.dir), indent=2))
    except (KeystoreError, OSError) as err:
        print(f"skybid fleet: error: {err}", file=sys.stderr)
        return 2
    return 0
