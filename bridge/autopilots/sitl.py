"""Real autopilot SITL processes for ``skybid run --autopilot``: finding the binary, starting one process per
drone in a run directory of its own, isolating it, reaching into its namespace and stopping it (adapter:
processes and sockets).

**Isolation.** Both autopilots bind fixed ports per instance, PX4 also fixed files (``/tmp/px4_lock-N``,
``/tmp/px4-sock-N``) and it sends to the GCS port 14550 that QGroundControl and ``skybid bridge`` use. As root,
each SITL process therefore runs in network, mount and pid namespaces of its own (``unshare``): its own
loopback, a private ``/tmp`` (a tmpfs; the run directory is bound back into it when it lies below ``/tmp``),
and it dies with the ``unshare`` process, which dies with us (``PR_SET_PDEATHSIG``): no exit path of the
launcher, not even SIGKILL, leaves an autopilot running. Parallel runs never meet. The launcher's sockets
reach a namespace through `socket_in_netns` (a socket keeps the network namespace it was created in).
Without root, ArduCopter runs unisolated with an instance number per drone (ports ``5760 + 10·I``); PX4 needs
the namespaces.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import enum
import os
import shutil
import signal
import socket
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from skybid.mavcodec import split_frames


class AutopilotKind(enum.Enum):
    PX4 = "px4"
    ARDUCOPTER = "arducopter"


#: Environment variable naming each autopilot's binary.
ENV_VARS = {AutopilotKind.PX4: "SKYBID_PX4", AutopilotKind.ARDUCOPTER: "SKYBID_ARDUCOPTER"}

#: Where the checkout's sibling folder keeps the binaries (``../shared/sitl`` of the repository).
SHARED_SITL_DIR = Path(__file__).resolve().parents[2].parent / "shared" / "sitl"
_DEFAULT_RELATIVE = {AutopilotKind.PX4: Path("px4") / "bin" / "px4",
                     AutopilotKind.ARDUCOPTER: Path("arducopter") / "arducopter"}

_CLONE_NEWNET = 0x40000000
RELAY_BUFFER_BYTES = 8 << 20
NAMESPACE_TIMEOUT_S = 10.0
MAX_PENDING_BYTES = 1 << 16
_PR_SET_PDEATHSIG = 1


class AutopilotError(RuntimeError):
    """An autopilot that cannot be found, started or made ready (a one-line message for the user)."""


def find_binary(kind: AutopilotKind, explicit: str | os.PathLike[str] | None = None,
                environ: Mapping[str, str] | None = None, shared_dir: Path | None = SHARED_SITL_DIR) -> Path:
    """The autopilot's SITL binary: ``explicit`` (``--autopilot-bin``), else ``$SKYBID_PX4`` /
    ``$SKYBID_ARDUCOPTER``, else ``../shared/sitl`` beside the checkout. For PX4 a folder means its
    ``bin/px4``. Raises `AutopilotError` with one line naming what was tried."""
    env = os.environ if environ is None else environ
    var = ENV_VARS[kind]
    tried: list[str] = []
    candidates: list[tuple[str, Path]] = []
    if explicit:
        candidates.append(("--autopilot-bin", Path(explicit)))
    elif env.get(var):
        candidates.append((f"${var}", Path(env[var])))
    elif shared_dir is not None:
        candidates.append(("default", shared_dir / _DEFAULT_RELATIVE[kind]))
    for source, path in candidates:
        if kind is AutopilotKind.PX4 and path.is_dir():
            path = path / "bin" / "px4"
        if path.is_file() and os.access(path, os.X_OK):
            return path.resolve()
        tried.append(f"{source} {path}")
    where = "; ".join(tried) if tried else "nothing"
    raise AutopilotError(f"no {kind.value} SITL binary found (tried {where}): pass --autopilot-bin PATH or set {var}")


def namespaces_available() -> bool:
    """Root with ``unshare``, ``ip`` and ``mount`` at hand: each autopilot can have namespaces of its own."""
    return os.geteuid() == 0 and all(shutil.which(tool) for tool in ("unshare", "ip", "mount"))


# In the new namespaces: loopback up, a private /tmp, the run directory bound back when it lies below /tmp
# (the mount resolves /proc/self/cwd to the directory itself, not to its now hidden path), then the autopilot.
_NS_SCRIPT = """set -e
ip link set lo up
mount -t tmpfs -o mode=1777,size=64m skybid-tmp /tmp
case "$1" in /tmp|/tmp/*) mkdir -p "$1"; mount -c --bind /proc/self/cwd "$1"; cd "$1";; esac
cd "$2"
shift 2
exec "$@"
"""


def _die_with_parent() -> None:  # runs in the child between fork and exec
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)


@dataclass(slots=True)
class SitlProcess:
    """One running autopilot. ``netns_pid``: a process in its network namespace (None: unisolated);
    ``init_pid``: the autopilot itself, the init of its pid namespace (None: unisolated)."""

    drone_id: int
    proc: asyncio.subprocess.Process
    log_path: Path
    run_dir: Path
    netns_pid: int | None
    init_pid: int | None = None

    @property
    def running(self) -> bool:
        return self.proc.returncode is None

    async def stop(self, timeout_s: float = 5.0) -> int:
        """Stop it and everything it started, and return once they are gone. Isolated: SIGKILL to the
        namespace's init (the autopilot: every process of its pid namespace dies with it; it keeps nothing
        worth a clean exit), then to ``unshare``. Unisolated: SIGTERM, then SIGKILL after ``timeout_s``."""
        if self.init_pid is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.init_pid, signal.SIGKILL)
        if self.proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                if self.netns_pid is not None:
                    self.proc.kill()
                else:
                    self.proc.terminate()
            try:
                async with asyncio.timeout(timeout_s):
                    await self.proc.wait()
            except TimeoutError:
                with contextlib.suppress(ProcessLookupError):
                    self.proc.kill()
                await self.proc.wait()
        if self.init_pid is not None:  # no longer our child's child once unshare is gone: wait until it is reaped
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(timeout_s):
                    while _alive(self.init_pid):
                        await asyncio.sleep(0.01)  # waiting for the kernel to finish a SIGKILL, bounded above
        assert self.proc.returncode is not None
        return self.proc.returncode


def _alive(pid: int) -> bool:
    """Running (a zombie counts as gone)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    return "State:\tZ" not in status


def _child_running(pid: int, program: str) -> int | None:
    """The child of ``pid`` that runs ``program`` (exec'ed), if any."""
    try:
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        return None
    for child in children:
        with contextlib.suppress(OSError):
            if Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0", 1)[0] == program.encode():
                return int(child)
    return None


async def start_sitl(drone_id: int, argv: Sequence[str], run_dir: Path, env: Mapping[str, str], isolated: bool,
                     workdir: str = ".", log_name: str = "autopilot.log") -> SitlProcess:
    """Start ``argv`` in ``run_dir/workdir`` (``run_dir`` created; everything the autopilot needs from the run
    belongs inside it, the only part of a run below /tmp that an isolated autopilot sees), its output in
    ``run_dir/log_name``; ``isolated``: in namespaces of its own (`namespaces_available` must hold)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    run_dir = run_dir.resolve()
    log_path = run_dir / log_name
    if isolated:
        cmd = ["unshare", "--net", "--mount", "--pid", "--fork", "--kill-child", "--",
               "sh", "-c", _NS_SCRIPT, "sh", str(run_dir), workdir, *argv]
        cwd = run_dir
    else:
        cmd, cwd = list(argv), run_dir / workdir
    with open(log_path, "wb") as log:
        try:
            proc = await asyncio.create_subprocess_exec(
                *cmd, cwd=cwd, env=dict(env), stdin=asyncio.subprocess.DEVNULL, stdout=log, stderr=log,
                preexec_fn=_die_with_parent, start_new_session=True)
        except OSError as err:
            raise AutopilotError(f"cannot start {argv[0]}: {err}") from err
    sitl = SitlProcess(drone_id, proc, log_path, run_dir, proc.pid if isolated else None)
    if isolated:
        # Its namespaces are ready (loopback up, /tmp private) once the script has exec'ed the autopilot:
        # a socket made in the namespace before that would be made in ours, or find no loopback address.
        try:
            async with asyncio.timeout(NAMESPACE_TIMEOUT_S):
                while (init := _child_running(proc.pid, argv[0])) is None:
                    if proc.returncode is not None:
                        raise AutopilotError(f"drone {drone_id}: its namespaces could not be set up (exit "
                                             f"{proc.returncode}); see {log_path}")
                    await asyncio.sleep(0.005)  # polling /proc for the exec, bounded above
        except TimeoutError:
            await sitl.stop()
            raise AutopilotError(f"drone {drone_id}: {argv[0]} did not start within {NAMESPACE_TIMEOUT_S:g} s; "
                                 f"see {log_path}") from None
        sitl.init_pid = init
    return sitl


def socket_in_netns(pid: int | None, family: socket.AddressFamily, kind: socket.SocketKind) -> socket.socket:
    """A non-blocking socket in the network namespace of process ``pid`` (None: ours). Created on a helper
    thread that enters the namespace and leaves it again (setns changes only the calling thread)."""
    if pid is None:
        sock = socket.socket(family, kind)
        sock.setblocking(False)
        return sock
    box: list[socket.socket | BaseException] = []

    def work() -> None:
        libc = ctypes.CDLL(None, use_errno=True)
        own = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
        try:
            target = os.open(f"/proc/{pid}/ns/net", os.O_RDONLY)
        except OSError as err:
            os.close(own)
            box.append(err)
            return
        try:
            if libc.setns(target, _CLONE_NEWNET) != 0:
                box.append(OSError(ctypes.get_errno(), f"setns into the network namespace of pid {pid}"))
                return
            try:
                box.append(socket.socket(family, kind))
            finally:
                if libc.setns(own, _CLONE_NEWNET) != 0:  # never leave this thread in the namespace
                    box.append(OSError(ctypes.get_errno(), "setns back"))
        finally:
            os.close(target)
            os.close(own)

    thread = threading.Thread(target=work, name="netns-socket")
    thread.start()
    thread.join()
    errors = [b for b in box if isinstance(b, BaseException)]
    socks = [b for b in box if isinstance(b, socket.socket)]
    if errors:
        for s in socks:
            s.close()
        raise AutopilotError(f"cannot reach the autopilot's namespace: {errors[0]}")
    sock = socks[0]
    sock.setblocking(False)
    return sock


# -- relays: the onboard process (in our namespace) to an autopilot (in its own) ------------------------------

class _UdpSide(asyncio.DatagramProtocol):
    def __init__(self, on_datagram: Callable[[bytes, tuple[str, int]], None]) -> None:
        self.on_datagram = on_datagram

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:  # e.g. ECONNREFUSED from a peer not up yet
        pass


@dataclass(slots=True)
class RelayStats:
    to_vehicle: int = 0
    from_vehicle: int = 0
    dropped: int = 0  # from the vehicle before the onboard process was heard


class UdpRelay:
    """PX4's API link across namespaces, handed to the onboard process as TCP. PX4 sends datagrams to
    ``vehicle_target_port`` (in its namespace, where we listen with a large receive buffer) and listens on
    ``vehicle_listen_port``; the onboard process connects to ``port`` (``tcp://``) in ours. TCP because a busy
    onboard process lost whole seconds of PX4's datagrams from its UDP receive buffer on 2 shared cores (its
    HEARTBEATs among them: "link lost"); a stream only queues. MAVLink frames delimit themselves both ways."""

    def __init__(self, netns_pid: int | None, vehicle_target_port: int, vehicle_listen_port: int) -> None:
        self.netns_pid = netns_pid
        self.vehicle_target_port = vehicle_target_port
        self.vehicle_listen_port = vehicle_listen_port
        self.stats = RelayStats()
        self.port = 0
        self._inner: asyncio.DatagramTransport | None = None
        self._server: asyncio.Server | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        inner = socket_in_netns(self.netns_pid, socket.AF_INET, socket.SOCK_DGRAM)
        with contextlib.suppress(OSError):  # root: beyond rmem_max
            inner.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), RELAY_BUFFER_BYTES)
        inner.bind(("127.0.0.1", self.vehicle_target_port))
        self._inner, _ = await loop.create_datagram_endpoint(lambda: _UdpSide(self._from_vehicle), sock=inner)
        self._server = await asyncio.start_server(self._accepted, "127.0.0.1", 0)
        self.port = int(self._server.sockets[0].getsockname()[1])

    def send_to_vehicle(self, data: bytes) -> None:
        """A datagram of the launcher's own to the autopilot's API link (e.g. stream settings)."""
        if self._inner is not None:
            self._inner.sendto(data, ("127.0.0.1", self.vehicle_listen_port))

    def _from_vehicle(self, data: bytes, _addr: tuple[str, int]) -> None:
        if self._writer is None or self._writer.is_closing():
            self.stats.dropped += 1
            return
        self.stats.from_vehicle += 1
        self._writer.write(data)

    async def _accepted(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self._writer is not None:
            self._writer.close()  # one onboard process per vehicle: the newest connection wins
        self._writer = writer
        pending = b""
        try:
            while data := await reader.read(65536):
                buf = pending + data
                frames, left = split_frames(buf)
                pending = buf[len(buf) - left:] if left else b""
                if not frames and len(pending) > MAX_PENDING_BYTES:
                    pending = b""  # not MAVLink: dropped rather than kept growing
                if frames:
                    self.stats.to_vehicle += 1
                    self.send_to_vehicle(b"".join(frames))
        except (ConnectionError, OSError):
            pass
        finally:
            writer.close()
            if self._writer is writer:
                self._writer = None

    def close(self) -> None:
        if self._server is not None:
            self._server.close()
        if self._writer is not None:
            self._writer.close()
        if self._inner is not None:
            self._inner.close()


class TcpRelay:
    """ArduCopter's SERIAL0 (a TCP server in its namespace) at a free port of ours: each connection we accept is
    joined to a new connection to the autopilot."""

    def __init__(self, netns_pid: int | None, vehicle_port: int) -> None:
        self.netns_pid = netns_pid
        self.vehicle_port = vehicle_port
        self.stats = RelayStats()
        self.port = 0
        self._server: asyncio.Server | None = None
        self._writers: set[asyncio.StreamWriter] = set()

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._accepted, "127.0.0.1", 0)
        self.port = int(self._server.sockets[0].getsockname()[1])

    async def _accepted(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            up_reader, up_writer = await open_tcp_in_netns(self.netns_pid, self.vehicle_port)
        except OSError:
            writer.close()
            return
        self._writers.update((writer, up_writer))

        async def pipe(src: asyncio.StreamReader, dst: asyncio.StreamWriter, up: bool) -> None:
            try:
                while data := await src.read(65536):
                    dst.write(data)
                    if up:
                        self.stats.to_vehicle += 1
                    else:
                        self.stats.from_vehicle += 1
                    await dst.drain()
            except (ConnectionError, OSError):
                pass
            finally:
                dst.close()

        try:
            await asyncio.gather(pipe(reader, up_writer, True), pipe(up_reader, writer, False))
        finally:
            self._writers.difference_update((writer, up_writer))

    def close(self) -> None:
        if self._server is not None:
            self._server.close()
        for writer in list(self._writers):  # the pipes see end-of-stream and finish
            writer.close()


async def open_tcp_in_netns(netns_pid: int | None, port: int) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    """A TCP connection to ``127.0.0.1:port`` in the namespace of ``netns_pid`` (None: ours)."""
    sock = socket_in_netns(netns_pid, socket.AF_INET, socket.SOCK_STREAM)
    try:
        await asyncio.get_running_loop().sock_connect(sock, ("127.0.0.1", port))
    except OSError:
        sock.close()
        raise
    return await asyncio.open_connection(sock=sock)

