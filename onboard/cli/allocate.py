"""``skybid allocate``: allocate an instance's waypoints to its drones and print the assignment as JSON.

By default the allocation runs in this process (the centralised replay of the decentralized auction).
With ``--over-zenoh`` one process per drone is started on loopback zenoh (peer mode, multicast off); they
agree over gossip and the command prints the agreed assignment, which is exactly the centralised one.

    skybid allocate INSTANCE.json [--rule auction|chaos-bid] [--over-zenoh [--loss P] [--latency-ms MS]]

Output: ``{"assignment": {"<drone id>": [waypoint ids in visiting order]}, "makespan_s": ...,
"route_length_m": {...}, "unassigned": [...], "assignment_hash": ...}`` (over zenoh also ``"over_zenoh"``
with the epoch, rounds, messages and wall time to agreement). Bad input: one error line on stderr, exit 2.

The drone processes are this module's hidden worker mode (``python -m onboard.cli.allocate INSTANCE.json
--drone ID --connect ENDPOINT ...``). This module only parses arguments and dispatches: the worker is
:mod:`onboard.cli.allocate_worker` (its stdio protocol is documented there), the parent that launches and
drives the workers is :mod:`onboard.cli.allocate_fleet` (``Fleet``, ``launch_fleet``; also used by tests and
benchmarks), and the centralised allocation is :func:`onboard.allocation.auction.allocate_json`.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from onboard.allocation.auction import allocate_json
from onboard.allocation.epoch import AllocatorConfig, AllocatorKind
from onboard.allocation.instance import Instance, InstanceError, instance_from_json
from onboard.cli.allocate_fleet import FleetError, allocate_over_zenoh
from onboard.cli.allocate_worker import WorkerOptions, run_worker

__all__ = ["DESCRIPTION", "CliError", "add_arguments", "main", "run_from_args"]

PROG = "skybid allocate"
DESCRIPTION = """Allocate an instance's waypoints to its drones and print the assignment as JSON.

By default the allocation runs in this process. With --over-zenoh one process per drone is started on
loopback zenoh (peer mode, multicast off); they agree over gossip and the agreed assignment is printed,
which is exactly the centralised one (plus an "over_zenoh" entry with epoch, rounds, messages, wall time).
Bad input: one error line on stderr, exit status 2. See docs/zenoh.md."""
_MAX_ID = (1 << 31) - 1
_I64 = 1 << 63


class CliError(ValueError):
    """Bad command-line input (reported as one line, exit 2)."""


# ----------------------------------------------------------------------------------------------------
# Arguments
# ----------------------------------------------------------------------------------------------------


def _probability(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a probability in [0, 1), got {text!r}") from None
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"expected a probability in [0, 1), got {text!r}")
    return value


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}") from None
    if not value >= 0.0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return value


def _positive(text: str) -> float:
    value = _non_negative(text)
    if value <= 0.0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``skybid allocate`` (and of the hidden worker mode)."""
    p.add_argument("instance", metavar="INSTANCE.json",
                   help="drones, waypoints, speed (see onboard.allocation.instance)")
    p.add_argument(
        "--rule",
        choices=[k.value for k in AllocatorKind],
        default=AllocatorKind.AUCTION.value,
        help="bid rule: auction (SSI + local search, default) or chaos-bid (the paper's Algorithm 1)",
    )
    p.add_argument(
        "--over-zenoh", action="store_true", help="one process per drone on loopback zenoh; they agree over gossip"
    )
    p.add_argument(
        "--loss",
        type=_probability,
        default=0.0,
        help="with --over-zenoh: injected loss probability per received message (default 0)",
    )
    p.add_argument(
        "--latency-ms",
        type=_non_negative,
        default=0.0,
        help="with --over-zenoh: injected latency per received message, ms (default 0)",
    )
    p.add_argument("--seed", type=int, default=0, help="with --over-zenoh: seed of the injected faults")
    p.add_argument(
        "--timeout",
        type=_positive,
        default=120.0,
        help="with --over-zenoh: seconds to wait for agreement (default 120)",
    )
    p.add_argument(
        "--log-level",
        default="WARNING",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="log level on stderr (default WARNING)",
    )
    hidden = argparse.SUPPRESS
    p.add_argument("--drone", type=int, default=None, help=hidden)
    p.add_argument("--connect", action="append", default=[], help=hidden)
    p.add_argument("--zenoh", default=None, help=hidden)  # a json5 config file instead of the loopback peer
    p.add_argument("--mission", default=None, help=hidden)
    p.add_argument("--wait-go", action="store_true", help=hidden)
    p.add_argument("--join-timeout", type=_positive, default=30.0, help=hidden)
    p.add_argument("--agree-timeout", type=_positive, default=10.0, help=hidden)
    p.add_argument("--jitter-ms", type=_non_negative, default=0.0, help=hidden)
    p.add_argument("--max-wall-s", type=_positive, default=600.0, help=hidden)
    p.add_argument("--profile-out", default=None, help=hidden)


def _load_instance(path: str) -> tuple[str, Instance]:
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise CliError(f"cannot read {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise CliError(f"{path}: not UTF-8 text ({exc.reason})") from None
    try:
        return text, instance_from_json(text)
    except InstanceError as exc:
        raise CliError(f"{path}: {exc}") from None


def _check_bus_ids(instance: Instance, path: str) -> None:
    for d in instance.drones:
        if not 0 <= d.drone_id <= _MAX_ID:
            raise CliError(f"{path}: drone id {d.drone_id} cannot be used over zenoh (0..{_MAX_ID})")
    for w in instance.waypoints:
        if not -_I64 <= w.waypoint_id < _I64:
            raise CliError(f"{path}: waypoint id {w.waypoint_id} does not fit 64 bits")


def run_from_args(args: argparse.Namespace) -> int:
    """``skybid allocate`` (or a worker, with the hidden ``--drone``)."""
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr
    )
    config = AllocatorConfig.for_kind(AllocatorKind(args.rule))
    try:
        text, instance = _load_instance(args.instance)
        if args.drone is not None:
            return run_worker(_worker_options(args), instance, config)
        if not args.over_zenoh:
            _print(allocate_json(text, config))
            return 0
        _check_bus_ids(instance, args.instance)
        output = asyncio.run(
            allocate_over_zenoh(
                args.instance,
                [d.drone_id for d in instance.drones],
                rule=args.rule,
                loss=args.loss,
                latency_ms=args.latency_ms,
                seed=args.seed,
                timeout_s=args.timeout,
            )
        )
    except CliError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except FleetError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    _print(output)
    return 0


def _worker_options(args: argparse.Namespace) -> WorkerOptions:
    return WorkerOptions(
        drone_id=args.drone,
        instance_path=args.instance,
        mission=args.mission,
        zenoh_file=args.zenoh,
        connect=tuple(args.connect),
        join_timeout_s=args.join_timeout,
        agree_timeout_s=args.agree_timeout,
        loss=args.loss,
        latency_ms=args.latency_ms,
        jitter_ms=args.jitter_ms,
        seed=args.seed,
        wait_go=args.wait_go,
        max_wall_s=args.max_wall_s,
        profile_out=args.profile_out,
    )


def _print(doc: Mapping[str, object]) -> None:
    sys.stdout.write(json.dumps(doc) + "\n")
    sys.stdout.flush()


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog=PROG, description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_arguments(parser)
    return run_from_args(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
