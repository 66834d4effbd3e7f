"""Start the real autopilots (../shared/sitl) for the fidelity recorders, each in private namespaces.

Both autopilots bind fixed ports (ArduCopter TCP 5760, PX4 UDP 14580/14540) and PX4 fixed /tmp paths, and
other engineers run them on the same machine. So a recorder re-runs itself under ``unshare`` (mount, network
and pid namespaces, as root): inside, /tmp is a fresh tmpfs and loopback is private, and when the recorder
exits the kernel ends every process it started. The run directory lives outside /tmp (the tmpfs hides it).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

# The SITL builds beside the checkout (../shared/sitl), as in CI; SKYBID_SITL_DIR or the binaries' own variables
# point elsewhere.
SITL_DIR = Path(os.environ.get("SKYBID_SITL_DIR", Path(__file__).resolve().parents[3] / "shared" / "sitl"))
ARDUCOPTER_BIN = Path(os.environ.get("SKYBID_ARDUCOPTER", SITL_DIR / "arducopter" / "arducopter"))
PX4_BIN = Path(os.environ.get("SKYBID_PX4", SITL_DIR / "px4" / "bin" / "px4"))
INSIDE_ENV = "SKYBID_FIDELITY_INSIDE_NS"
HOME = (47.397742, 8.545594, 488.0, 0.0)  # the README's home, also skybid's default origin


def in_private_namespace() -> bool:
    return os.environ.get(INSIDE_ENV) == "1"


def outside_tmp(*paths: Path) -> None:
    """The private /tmp hides the real one: directories the recorder writes must live elsewhere."""
    for p in paths:
        resolved = p.resolve()
        if resolved == Path("/tmp") or Path("/tmp") in resolved.parents:
            raise SystemExit(f"{p} is under /tmp, which the autopilot's private namespace hides; use e.g. /var/tmp")


def reexec_in_private_namespace(module: str, argv: Sequence[str]) -> int:
    """Run ``python -m module argv`` again inside new mount/net/pid namespaces; returns its exit code."""
    if os.geteuid() != 0:
        raise SystemExit("the recorders need root for unshare (private /tmp and loopback for the autopilots)")
    cmd = ["unshare", "--mount", "--net", "--pid", "--fork", "--mount-proc", "--",
           sys.executable, "-m", module, *argv]
    env = {**os.environ, INSIDE_ENV: "1", "PYTHONPATH": os.pathsep.join(sys.path)}
    return subprocess.call(cmd, env=env)


def setup_private_namespace() -> None:
    """Inside the namespaces: a private /tmp and an up loopback interface."""
    subprocess.run(["mount", "-t", "tmpfs", "tmpfs", "/tmp"], check=True)
    subprocess.run(["ip", "link", "set", "lo", "up"], check=True)


@dataclass(frozen=True)
class RunningSitl:
    url: str  # a pymavlink connection string for the companion/GCS link
    autopilot: str  # "px4" | "arducopter"
    speedup: float
    log_path: Path


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _wait_for_text(log_path: Path, text: str, proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if log_path.exists() and text in log_path.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            raise RuntimeError(f"autopilot exited with {proc.returncode}:\n{log_path.read_text(errors='replace')}")
        time.sleep(0.1)  # polling the console log for a line, bounded by the deadline
    raise TimeoutError(f"{text!r} not in {log_path} after {timeout_s} s")


def _px4_bin_dir(workdir: Path) -> Path:
    """px4 plus its per-module links (the shared copy has plain files where links should be)."""
    bindir = workdir / "px4bin"
    bindir.mkdir(parents=True, exist_ok=True)
    src = PX4_BIN.parent
    link = bindir / "px4"
    if not link.exists():
        link.symlink_to(PX4_BIN.resolve())
    for f in src.iterdir():
        target = bindir / f.name
        if f.name == "px4" or target.exists() or target.is_symlink():
            continue
        if f.name.endswith(".sh"):
            shutil.copy(f, target)
        elif f.name.startswith("px4-"):
            target.symlink_to("px4")
    return bindir


@contextlib.contextmanager
def px4_sih(workdir: Path, speed_factor: float = 1.0, ready_timeout_s: float = 60.0,
            wait_for: str = "Ready for takeoff!") -> Iterator[RunningSitl]:
    """PX4 SIH (sihsim_quadx), instance 0, from a fresh rootfs (no stored parameters); companion link on
    ``udpin:127.0.0.1:14540``. Waits for ``wait_for`` on the console (default: ready to arm)."""
    bindir = _px4_bin_dir(workdir)
    rootfs = workdir / "px4-rootfs"
    shutil.rmtree(rootfs, ignore_errors=True)
    rootfs.mkdir(parents=True)
    (rootfs / "etc").symlink_to((PX4_BIN.parent.parent / "etc").resolve())
    log_path = rootfs / "px4.out"
    env = {**os.environ, "PX4_SIM_MODEL": "sihsim_quadx", "PX4_SIMULATOR": "sihsim",
           "PX4_SIM_SPEED_FACTOR": f"{speed_factor:g}"}
    with open(log_path, "wb") as log:
        proc = subprocess.Popen([str(bindir / "px4"), "-i", "0", "-d"], cwd=rootfs, env=env,
                                stdin=subprocess.DEVNULL, stdout=log, stderr=log)
    try:
        _wait_for_text(log_path, wait_for, proc, ready_timeout_s)
        yield RunningSitl("udpin:127.0.0.1:14540", "px4", speed_factor, log_path)
    finally:
        _stop(proc)


@contextlib.contextmanager
def arducopter(workdir: Path, speedup: float = 5.0) -> Iterator[RunningSitl]:
    """ArduCopter SITL, ``--model +`` with ``--defaults copter.parm`` and wiped storage; TCP 5760."""
    rundir = workdir / "arducopter-run"
    shutil.rmtree(rundir, ignore_errors=True)
    rundir.mkdir(parents=True)
    log_path = rundir / "arducopter.out"
    home = ",".join(repr(v) for v in HOME)
    cmd = [str(ARDUCOPTER_BIN), "--model", "+", "--speedup", f"{speedup:g}",
           "--defaults", str(ARDUCOPTER_BIN.parent / "copter.parm"), "-I", "0", "--sysid", "1", "--home", home, "-w"]
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(cmd, cwd=rundir, stdin=subprocess.DEVNULL, stdout=log, stderr=log)
    try:
        _wait_for_text(log_path, "Waiting for connection", proc, 30.0)
        yield RunningSitl("tcp:127.0.0.1:5760", "arducopter", speedup, log_path)
    finally:
        _stop(proc)
