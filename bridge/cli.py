"""The ``skybid`` command: one entry point, a subcommand per tool.

Subcommands import their component lazily, so ``skybid sim`` never loads zenoh and ``--help`` is fast.
"""

from __future__ import annotations

import argparse
import sys


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="skybid",
        description="Decentralized multi-drone monitoring missions in software-in-the-loop, over MAVLink 2 and zenoh.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    from simvehicle import cli as sim_cli

    sim = sub.add_parser("sim", help="run a world of simulated MAVLink 2 quadrotors (PX4 or ArduPilot flavour)",
                         description=sim_cli.__doc__)
    sim_cli.add_arguments(sim)
    sim.set_defaults(handler=sim_cli.run_from_args)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    code: int = args.handler(args)
    return code


if __name__ == "__main__":
    sys.exit(main())
