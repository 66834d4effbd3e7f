"""The dependency rule and the no-I/O rule for cores (style guide Part A §1-§2), checked on the AST of every
module, so that a violation anywhere in a file (inside a function, behind TYPE_CHECKING, via importlib) fails.

- `simvehicle` imports nothing from `onboard` or `bridge`; `onboard` nothing from `bridge` or `simvehicle`;
  the shared wire package `skybid` none of the three (its process-launching test kit `skybid/testing.py`
  excepted).
- Inside `onboard`, each concept subpackage imports only what its `__init__` docstring allows
  (`SUBPACKAGE_RULES`): control and allocation only themselves (and every module there is a pure core),
  gossip also allocation, vehicle also the gossip schema, mission everything but the command line. Inside
  `simvehicle`, autopilot imports only itself, world also autopilot, mavlink also world; none the adapters.
- Pure cores never import asyncio, socket, threading, time, zenoh or subprocess, and never call print;
  only `skybid/mavcodec.py` may import pymavlink.
- No import cycles among the project's modules (every import counts, lazy ones inside functions too).
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("simvehicle", "onboard", "bridge", "skybid")

FORBIDDEN_PACKAGES: dict[str, frozenset[str]] = {
    "simvehicle": frozenset({"onboard", "bridge"}),
    "onboard": frozenset({"bridge", "simvehicle"}),
    "skybid": frozenset({"simvehicle", "onboard", "bridge"}),
}
EXEMPT = frozenset({"skybid/testing.py"})

# Inside onboard and simvehicle: a subpackage may import only these prefixes of its package (and skybid, and
# third parties).
SUBPACKAGE_RULES: dict[str, tuple[str, ...]] = {
    "onboard.control": ("onboard.control",),
    "onboard.allocation": ("onboard.allocation",),
    "onboard.gossip": ("onboard.gossip", "onboard.allocation"),
    "onboard.vehicle": ("onboard.vehicle", "onboard.gossip"),
    "onboard.mission": ("onboard.control", "onboard.allocation", "onboard.gossip", "onboard.vehicle",
                        "onboard.mission"),
    # simvehicle's cores in dependency order (its __init__): autopilot <- world <- mavlink <- the adapters
    "simvehicle.autopilot": ("simvehicle.autopilot",),
    "simvehicle.world": ("simvehicle.world", "simvehicle.autopilot"),
    "simvehicle.mavlink": ("simvehicle.mavlink", "simvehicle.autopilot", "simvehicle.world"),
}
PURE_SUBPACKAGES = ("onboard/control", "onboard/allocation")  # every module in these is a core

CORES = (
    *sorted(str(p.relative_to(ROOT)) for d in PURE_SUBPACKAGES for p in (ROOT / d).glob("*.py")),
    *(f"simvehicle/world/{m}.py" for m in ("physics", "quadrotor", "params", "contacts", "world", "config")),
    *(f"simvehicle/autopilot/{m}.py" for m in ("interface", "flavor", "core", "px4", "ardupilot", "factory", "guidance",
                                               "parameters")),
    *(f"simvehicle/mavlink/{m}.py" for m in ("base", "streams", "commands", "setpoints", "parameters", "mission",
                                             "server", "link_faults")),
    "simvehicle/faults.py",
    *(f"onboard/gossip/{m}.py" for m in ("bus", "bus_wire", "bus_keys", "bus_records", "bus_states", "bus_progress",
                                         "bus_poses", "consensus", "events", "membership", "timers")),
    *(f"onboard/vehicle/{m}.py" for m in ("link_config", "link_events", "link_state", "link_commands", "link_setpoints",
                                          "link_actions", "link_supervision", "link_receive", "link_core",
                                          "telemetry")),
    *(f"onboard/mission/{m}.py" for m in ("phases", "plan")),
    *(f"skybid/{m}.py" for m in ("frames", "endpoints", "flavors", "mavcodec", "scenario", "scenario_reader")),
    "bridge/metrics.py",
    "bridge/variants.py",
    "bridge/batch_report.py",
)
IO_MODULES = frozenset({"asyncio", "socket", "threading", "time", "zenoh", "subprocess"})
PYMAVLINK_ALLOWED = frozenset({"skybid/mavcodec.py"})


@dataclass(frozen=True)
class Use:
    what: str  # an imported module, or "print()"
    line: int


def _resolve(module: str | None, level: int, path: str) -> str:
    """Absolute module name of an ImportFrom (relative imports resolved against the file's package)."""
    if level == 0:
        return module or ""
    parts = path.removesuffix(".py").split("/")  # a/b/c.py and a/b/__init__.py both live in package a.b
    return ".".join([*parts[:-level], *([module] if module else [])])


def uses(source: str, path: str) -> list[Use]:
    """Every module a file imports (statically or through importlib / __import__) and every print() call."""
    out: list[Use] = []
    for node in ast.walk(ast.parse(source, filename=path)):
        if isinstance(node, ast.Import):
            out += [Use(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(node.module, node.level, path)
            out.append(Use(base, node.lineno))
            # "from pkg import x": x may be a module (a class or function name matches no module: harmless)
            out += [Use(f"{base}.{alias.name}", node.lineno) for alias in node.names if alias.name != "*"]
        elif isinstance(node, ast.Call):
            f = node.func
            name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ""
            if isinstance(f, ast.Name) and f.id == "print":
                out.append(Use("print()", node.lineno))
            elif name in ("import_module", "__import__") and node.args and isinstance(node.args[0], ast.Constant) \
                    and isinstance(node.args[0].value, str):
                out.append(Use(node.args[0].value, node.lineno))
    return out


def _top(module: str) -> str:
    return module.split(".", 1)[0]


def _modules() -> list[str]:
    return sorted(str(p.relative_to(ROOT)) for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def _uses_of(rel: str) -> list[Use]:
    return uses((ROOT / rel).read_text(encoding="utf-8"), rel)


def dependency_violations(rel: str, found: list[Use]) -> list[str]:
    pkg = rel.split("/", 1)[0]
    banned = FORBIDDEN_PACKAGES.get(pkg, frozenset())
    if rel in EXEMPT:
        return []
    return [f"{rel}:{u.line} imports {u.what}" for u in found if _top(u.what) in banned]


def module_name(rel: str) -> str:
    """onboard/gossip/bus.py -> onboard.gossip.bus; onboard/gossip/__init__.py -> onboard.gossip."""
    return rel.removesuffix(".py").removesuffix("/__init__").replace("/", ".")


def subpackage_violations(rel: str, found: list[Use]) -> list[str]:
    name = module_name(rel)
    rule = next((allowed for pkg, allowed in SUBPACKAGE_RULES.items() if name == pkg or name.startswith(pkg + ".")),
                None)
    if rule is None:
        return []
    bad = []
    for u in found:
        if _top(u.what) == _top(name) and u.what != _top(name) \
                and not any(u.what == a or u.what.startswith(a + ".") for a in rule):
            bad.append(f"{rel}:{u.line} imports {u.what}")
    return bad


def import_graph(modules: dict[str, list[Use]]) -> dict[str, set[str]]:
    """Module -> the project modules it imports (a name imported from a module counts as that module)."""
    known = set(modules)
    graph: dict[str, set[str]] = {}
    for name, found in modules.items():
        graph[name] = {u.what for u in found if u.what in known and u.what != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def core_violations(rel: str, found: list[Use]) -> list[str]:
    bad = []
    for u in found:
        if u.what == "print()":
            bad.append(f"{rel}:{u.line} calls print()")
        elif _top(u.what) in IO_MODULES:
            bad.append(f"{rel}:{u.line} imports {u.what}")
        elif _top(u.what) == "pymavlink" and rel not in PYMAVLINK_ALLOWED:
            bad.append(f"{rel}:{u.line} imports {u.what} (only skybid/mavcodec.py may)")
    return bad


# -- the rules, on the repository ----------------------------------------------------------------------
def test_the_walk_sees_every_package() -> None:
    mods = _modules()
    for pkg in PACKAGES:
        assert any(m.startswith(f"{pkg}/") for m in mods), pkg
    assert len(mods) > 20


@pytest.mark.parametrize("rel", _modules())
def test_dependency_rule(rel: str) -> None:
    assert dependency_violations(rel, _uses_of(rel)) == []


@pytest.mark.parametrize("rel", [m for m in _modules() if m.startswith(("onboard/", "simvehicle/"))])
def test_subpackage_rule(rel: str) -> None:
    assert subpackage_violations(rel, _uses_of(rel)) == []


def test_no_import_cycles() -> None:
    graph = import_graph({module_name(rel): _uses_of(rel) for rel in _modules()})
    assert cycles(graph) == []


def test_onboard_is_split_by_concept() -> None:
    subpackages = {p.parent.name for p in (ROOT / "onboard").glob("*/__init__.py")}
    assert {"control", "allocation", "gossip", "vehicle", "mission"} <= subpackages
    for sub in subpackages:
        assert ast.get_docstring(ast.parse((ROOT / "onboard" / sub / "__init__.py").read_text())), sub
    assert sorted(p.name for p in (ROOT / "onboard").glob("*.py")) == ["__init__.py", "__main__.py"]


@pytest.mark.parametrize("rel", CORES)
def test_cores_do_no_io(rel: str) -> None:
    assert (ROOT / rel).is_file(), f"{rel} is listed as a core but does not exist"
    assert core_violations(rel, _uses_of(rel)) == []


def test_cycle_finder_finds_a_cycle_and_only_cycles() -> None:
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set(), "c": {"a", "b"}}) == []
    found = {module_name("bridge/x.py"): uses("def f():\n    from bridge import y\n", "bridge/x.py"),
             module_name("bridge/y.py"): uses("from bridge.x import z\n", "bridge/y.py")}
    assert cycles(import_graph(found)) == [["bridge.x", "bridge.y"]]


@pytest.mark.parametrize(("source", "rel", "bad"), [
    ("from onboard.mission.events import EventLog\n", "onboard/control/clbf.py", True),
    ("from onboard.gossip import bus\n", "onboard/allocation/auction.py", True),
    ("from onboard.vehicle.link import VehicleLink\n", "onboard/gossip/consensus.py", True),
    ("from onboard.cli.daemon import main\n", "onboard/mission/runner.py", True),
    ("from onboard.control.geometry import Sphere\n", "onboard/control/clbf.py", False),
    ("from onboard.allocation.instance import Drone\n", "onboard/gossip/consensus.py", False),
    ("from onboard.vehicle.link import VehicleLink\n", "onboard/mission/runner.py", False),
    ("from onboard.mission.runner import x\n", "onboard/cli/daemon.py", False),
    ("from simvehicle.world.world import World\n", "simvehicle/autopilot/core.py", True),
    ("from simvehicle.mavlink.server import VehicleServer\n", "simvehicle/world/world.py", True),
    ("from simvehicle.autopilot.core import Autopilot\n", "simvehicle/world/world.py", False),
    ("from simvehicle.run import x\n", "simvehicle/mavlink/server.py", True),
])
def test_subpackage_checker(source: str, rel: str, bad: bool) -> None:
    assert bool(subpackage_violations(rel, uses(source, rel))) is bad


# -- the checker itself can fail -----------------------------------------------------------------------
@pytest.mark.parametrize(("source", "rel", "expected"), [
    ("from onboard.control.clbf import x\n", "simvehicle/world.py", ["onboard.control.clbf"]),
    ("import bridge.cli\n", "onboard/mission/circle.py", ["bridge.cli"]),
    ("def f():\n    import simvehicle.world\n", "onboard/allocation/auction.py", ["simvehicle.world"]),
    ("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from onboard import bus\n", "skybid/frames.py",
     ["onboard"]),
    ("import importlib\nimportlib.import_module('bridge.metrics')\n", "skybid/flavors.py", ["bridge.metrics"]),
])
def test_checker_finds_forbidden_imports(source: str, rel: str, expected: list[str]) -> None:
    found = uses(source, rel)
    assert dependency_violations(rel, found), found
    for e in expected:
        assert any(u.what == e for u in found), (e, found)


@pytest.mark.parametrize(("source", "rel", "expected"), [
    ("from .frames import wrap_pi\n", "skybid/flavors.py", "skybid.frames"),
    ("from .. import frames\n", "skybid/sub/x.py", "skybid.frames"),
    ("from . import world\n", "simvehicle/__init__.py", "simvehicle.world"),
])
def test_relative_imports_are_resolved(source: str, rel: str, expected: str) -> None:
    assert expected in [u.what for u in uses(source, rel)]


def test_checker_allows_the_exemption_and_own_package() -> None:
    assert dependency_violations("skybid/testing.py", uses("import simvehicle.cli\n", "skybid/testing.py")) == []
    rel = "onboard/mission/circle.py"
    assert dependency_violations(rel, uses("from onboard.gossip.bus import X\nimport skybid.mavcodec\n", rel)) == []
    assert dependency_violations("bridge/cli.py", uses("from onboard.gossip.bus import X\n", "bridge/cli.py")) == []


@pytest.mark.parametrize("source", [
    "import asyncio\n", "import time\n", "from time import monotonic\n", "import socket as s\n",
    "from threading import Thread\n", "import zenoh\n", "import subprocess\n", "print('hi')\n",
    "def f():\n    print(1)\n", "from pymavlink import mavutil\n", "import asyncio.tasks\n",
])
def test_checker_finds_io_in_a_core(source: str) -> None:
    assert core_violations("simvehicle/world.py", uses(source, "simvehicle/world.py"))


@pytest.mark.parametrize("source", [
    "import datetime\n", "import timeit_like_name\n", "x.print()\n", "import math, struct\n",
    "from dataclasses import dataclass\n",
])
def test_checker_does_not_flag_innocent_code(source: str) -> None:
    assert core_violations("simvehicle/world.py", uses(source, "simvehicle/world.py")) == []


def test_mavcodec_may_import_pymavlink() -> None:
    rel = "skybid/mavcodec.py"
    assert core_violations(rel, uses("from pymavlink.dialects.v20 import common\n", rel)) == []
