"""MAVLink 2 codec with no I/O: bytes in, messages out; messages in, bytes out.

It wraps pymavlink's generated ``MAVLink`` class (the only pymavlink object skybid keeps), adding what a
server facing arbitrary input needs: a framing layer that resynchronises after garbage, truncation and bad
CRCs (the C library's behaviour, where pymavlink would drop a whole buffer or raise), per-cause counters, and
MAVLink 2 signing that tells *unsigned* from *wrongly signed* frames.

Adapters own the sockets; they feed ``receive_data`` and write what ``encode`` returns.
"""

from __future__ import annotations

import enum
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeAlias

# ArduPilot's dialect is a superset of common.xml; it adds what the ArduPilot flavour speaks (EKF_STATUS_REPORT).
from pymavlink.dialects.v20 import ardupilotmega as mavlink

#: A decoded pymavlink message (pymavlink ships no type information, so this is Any to mypy).
MAVLinkMessage: TypeAlias = Any
MAVError = mavlink.MAVError

_V2_MARKER = 0xFD
_V1_MARKER = 0xFE
_V2_HEADER_LEN = 10
_V1_HEADER_LEN = 6
_CRC_LEN = 2
_SIGNATURE_LEN = 13
_IFLAG_SIGNED = 0x01

#: Seconds between the Unix epoch and the MAVLink signing epoch (2015-01-01).
SIGNING_EPOCH_UNIX_S = 1420070400


def signing_timestamp(unix_time_s: float) -> int:
    """MAVLink signing timestamp (10 µs ticks since 2015-01-01) for a wall-clock time.

    Signing timestamps guard against replay across runs, so they come from the wall clock (passed in by the
    adapter), never from simulation time.
    """
    return max(0, int((unix_time_s - SIGNING_EPOCH_UNIX_S) * 100_000))


class Drop(enum.Enum):
    """Why received bytes were dropped."""

    GARBAGE = "garbage"  # bytes outside any frame
    BAD_CRC = "bad_crc"
    BAD_HEADER = "bad_header"
    UNSIGNED = "unsigned"  # unsigned frame while signing is required
    BAD_SIGNATURE = "bad_signature"  # wrong key, or a replayed / stale timestamp
    UNKNOWN_MESSAGE = "unknown_message"  # valid framing, message id not in the dialect
    BAD_PAYLOAD = "bad_payload"


@dataclass(slots=True)
class CodecStats:
    """Counters of a codec; frames by outcome, garbage in bytes."""

    frames_ok: int = 0
    frames_sent: int = 0
    dropped: dict[Drop, int] = field(default_factory=lambda: dict.fromkeys(Drop, 0))

    @property
    def frames_dropped(self) -> int:
        return sum(n for cause, n in self.dropped.items() if cause is not Drop.GARBAGE)

    def as_dict(self) -> dict[str, int]:
        return {"frames_ok": self.frames_ok, "frames_sent": self.frames_sent,
                **{cause.value: n for cause, n in self.dropped.items()}}


class _NullFile:
    def write(self, _data: bytes) -> None:  # pymavlink's send() path is not used
        pass


@dataclass(frozen=True, slots=True)
class SigningConfig:
    """MAVLink 2 signing for one link.

    Parameters
    ----------
    key:
        32-byte secret key.
    link_id:
        Our link id in outgoing signatures.
    initial_timestamp:
        First outgoing timestamp (10 µs ticks since 2015), see `signing_timestamp`.
    accept_unsigned:
        Accept unsigned frames (still counted). Wrongly signed frames are always rejected.
    sign_outgoing:
        Sign what we send.
    """

    key: bytes
    link_id: int = 0
    initial_timestamp: int = 0
    accept_unsigned: bool = False
    sign_outgoing: bool = True

    def __post_init__(self) -> None:
        if len(self.key) != 32:
            raise ValueError(f"a MAVLink signing key is 32 bytes, got {len(self.key)}")


class MavCodec:
    """One side of a MAVLink link: parses a byte stream and packs messages with our ids.

    Parameters
    ----------
    sysid, compid:
        Our system and component ids in outgoing frames.
    signing:
        Optional signing configuration.
    accept_unsigned_ids:
        Message ids accepted unsigned even when signing is required (e.g. RADIO_STATUS), as MAVLink allows.
    """

    def __init__(self, sysid: int, compid: int, signing: SigningConfig | None = None,
                 accept_unsigned_ids: frozenset[int] = frozenset()) -> None:
        self.mav = mavlink.MAVLink(_NullFile(), srcSystem=sysid, srcComponent=compid)
        self.stats = CodecStats()
        self._buf = bytearray()
        self._frame_signed = False
        self._accept_unsigned_ids = accept_unsigned_ids
        self._accept_unsigned = False
        if signing is not None:
            self.setup_signing(signing)

    # -- signing -------------------------------------------------------------------------------------
    def setup_signing(self, cfg: SigningConfig) -> None:
        s = self.mav.signing
        s.secret_key = cfg.key
        s.link_id = cfg.link_id
        s.timestamp = max(s.timestamp, cfg.initial_timestamp)
        s.sign_outgoing = cfg.sign_outgoing
        self._accept_unsigned = cfg.accept_unsigned
        s.allow_unsigned_callback = self._allow_unsigned

    def _allow_unsigned(self, _mav: Any, msg_id: int) -> bool:
        # pymavlink also asks this for wrongly signed frames; those are never let through.
        if self._frame_signed:
            return False
        return self._accept_unsigned or msg_id in self._accept_unsigned_ids

    @property
    def signing_enabled(self) -> bool:
        return self.mav.signing.secret_key is not None

    # -- sending -------------------------------------------------------------------------------------
    def encode(self, msg: MAVLinkMessage) -> bytes:
        """Pack a message with our ids and the next sequence number (signed if configured)."""
        buf: bytes = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.stats.frames_sent += 1
        return buf

    # -- receiving -----------------------------------------------------------------------------------
    def receive_data(self, data: bytes) -> list[MAVLinkMessage]:
        """Feed bytes from a stream; return every complete, valid message, in order."""
        self._buf += data
        return self._parse()

    def receive_datagram(self, data: bytes) -> list[MAVLinkMessage]:
        """Feed one UDP datagram: frames never span datagrams, so leftovers are dropped as truncated."""
        self._buf += data
        out = self._parse()
        while self._buf:
            # What is left starts with a marker whose frame would run past the datagram's end: a truncated
            # frame, or a false marker in front of real frames. Drop the marker byte and rescan the rest.
            self.stats.dropped[Drop.BAD_HEADER] += 1
            del self._buf[:1]
            out += self._parse()
        return out

    def _parse(self) -> list[MAVLinkMessage]:
        out: list[MAVLinkMessage] = []
        buf = self._buf
        while buf:
            start = _find_marker(buf)
            if start < 0:
                self.stats.dropped[Drop.GARBAGE] += len(buf)
                buf.clear()
                break
            if start:
                self.stats.dropped[Drop.GARBAGE] += start
                del buf[:start]
            frame_len = _frame_length(buf)
            if frame_len is None:  # header incomplete
                break
            if frame_len < 0:  # impossible header: skip this marker byte and rescan
                self.stats.dropped[Drop.BAD_HEADER] += 1
                del buf[:1]
                continue
            if len(buf) < frame_len:
                break
            frame = bytearray(buf[:frame_len])
            msg = self._decode(frame)
            if msg is None and self._last_drop is Drop.BAD_CRC:
                del buf[:1]  # maybe a false marker inside garbage: resynchronise on the next byte
                continue
            if msg is None and self._last_drop is Drop.UNKNOWN_MESSAGE and _has_marker(buf, 1, frame_len):
                # The CRC of an unknown id cannot be checked, so this may be a false marker whose "frame"
                # swallows real ones: count its first byte as garbage and rescan.
                self.stats.dropped[Drop.UNKNOWN_MESSAGE] -= 1
                self.stats.dropped[Drop.GARBAGE] += 1
                del buf[:1]
                continue
            del buf[:frame_len]
            if msg is not None:
                out.append(msg)
        return out

    _last_drop: Drop | None = None

    def _decode(self, frame: bytearray) -> MAVLinkMessage | None:
        self._frame_signed = frame[0] == _V2_MARKER and bool(frame[2] & _IFLAG_SIGNED)
        self._last_drop = None
        # pymavlink records a stream's timestamp before it compares the signature, so one forged frame with a
        # future timestamp would make every genuine frame of that stream "old": remember and restore it.
        timestamps = self.mav.signing.stream_timestamps
        stream = (frame[-_SIGNATURE_LEN], frame[5], frame[6]) if self._frame_signed else None
        before = timestamps.get(stream) if stream is not None else None
        try:
            msg = self.mav.decode(frame)
        except MAVError as err:
            text = str(getattr(err, "message", err))
            if "signature" in text:
                cause = Drop.BAD_SIGNATURE if self._frame_signed else Drop.UNSIGNED
                if stream is not None:
                    if before is None:
                        timestamps.pop(stream, None)
                    else:
                        timestamps[stream] = before
            elif "CRC" in text:
                cause = Drop.BAD_CRC
            else:
                cause = Drop.BAD_PAYLOAD
            self._last_drop = cause
            self.stats.dropped[cause] += 1
            return None
        except Exception:  # pymavlink raises assorted errors on hostile payloads
            self._last_drop = Drop.BAD_PAYLOAD
            self.stats.dropped[Drop.BAD_PAYLOAD] += 1
            return None
        if isinstance(msg, mavlink.MAVLink_unknown):
            self._last_drop = Drop.UNKNOWN_MESSAGE
            self.stats.dropped[Drop.UNKNOWN_MESSAGE] += 1
            return None
        self.stats.frames_ok += 1
        return msg


def _find_marker(buf: bytearray) -> int:
    i2 = buf.find(_V2_MARKER)
    i1 = buf.find(_V1_MARKER)
    if i1 < 0:
        return i2
    if i2 < 0:
        return i1
    return min(i1, i2)


def _has_marker(buf: bytearray, start: int, end: int) -> bool:
    return buf.find(_V2_MARKER, start, end) >= 0 or buf.find(_V1_MARKER, start, end) >= 0


def _frame_length(buf: bytearray) -> int | None:
    """Length of the frame starting at buf[0], None if more header bytes are needed, -1 if impossible."""
    if buf[0] == _V2_MARKER:
        if len(buf) < 3:
            return None
        if buf[2] & ~_IFLAG_SIGNED:
            return -1
        n = _V2_HEADER_LEN + buf[1] + _CRC_LEN
        return n + _SIGNATURE_LEN if buf[2] & _IFLAG_SIGNED else n
    if len(buf) < 2:
        return None
    return _V1_HEADER_LEN + buf[1] + _CRC_LEN


def raw_frame(msg: MAVLinkMessage) -> bytes:
    """The exact bytes a received message arrived in (signature included)."""
    return bytes(msg.get_msgbuf())


def split_frames(data: bytes) -> tuple[list[bytes], int]:
    """Split a concatenation of whole frames that a `MavCodec` already accepted (e.g. what the onboard tap
    forwards) without decoding them: ``(frames, bytes left over)``. Splitting stops at the first byte that does
    not start a complete frame; arbitrary input needs `MavCodec.receive_datagram` (resync, CRC, signatures)."""
    frames: list[bytes] = []
    i = 0
    while i < len(data):
        if data[i] not in (_V2_MARKER, _V1_MARKER):
            break
        n = _frame_length(bytearray(data[i:i + 3]))
        if n is None or n < 0 or i + n > len(data):
            break
        frames.append(data[i:i + n])
        i += n
    return frames, len(data) - i


def frame_ids(frame: bytes) -> tuple[int, int, int]:
    """``(sysid, compid, msgid)`` from a whole frame's header (see `split_frames`)."""
    if frame[0] == _V2_MARKER:
        return frame[5], frame[6], frame[7] | frame[8] << 8 | frame[9] << 16
    return frame[3], frame[4], frame[5]


OnMessage = Callable[[MAVLinkMessage], None]


class _ProtocolVersionMessage(mavlink.MAVLink_message):  # type: ignore[misc]
    """PROTOCOL_VERSION (300), which no pymavlink dialect defines (CRC extra 217, from the message definition)."""

    id = 300
    msgname = "PROTOCOL_VERSION"
    fieldnames: ClassVar[list[str]] = ["version", "min_version", "max_version", "spec_version_hash",
                                       "library_version_hash"]

    def __init__(self, version: int, min_version: int, max_version: int) -> None:
        super().__init__(300, "PROTOCOL_VERSION")
        self._fieldnames = self.fieldnames
        self.version, self.min_version, self.max_version = version, min_version, max_version
        self.spec_version_hash = self.library_version_hash = bytes(8)

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        payload = struct.pack("<HHH8s8s", self.version, self.min_version, self.max_version,
                              self.spec_version_hash, self.library_version_hash)
        packed: bytes = self._pack(mav, 217, payload, force_mavlink1=force_mavlink1)
        return packed


def protocol_version_message(version: int, min_version: int, max_version: int) -> MAVLinkMessage:
    """A PROTOCOL_VERSION message for `MavCodec.encode` (MAVLink versions as 100 x major + minor)."""
    return _ProtocolVersionMessage(version, min_version, max_version)


#: MAV_STANDARD_MODE values of pymavlink 2.4's development dialect (AVAILABLE_MODES.standard_mode).
STANDARD_MODE_NON_STANDARD, STANDARD_MODE_POSITION_HOLD, STANDARD_MODE_ALTITUDE_HOLD = 0, 1, 4
STANDARD_MODE_SAFE_RECOVERY, STANDARD_MODE_MISSION, STANDARD_MODE_LAND, STANDARD_MODE_TAKEOFF = 5, 6, 7, 8
MODE_PROPERTY_ADVANCED = 1


class _AvailableModesMessage(mavlink.MAVLink_message):  # type: ignore[misc]
    """AVAILABLE_MODES (435), in pymavlink's development dialect only (CRC extra 134, from that dialect); only
    sent, never decoded, so the codec's ardupilotmega dialect stays as it is for everything else."""

    id = 435
    msgname = "AVAILABLE_MODES"
    fieldnames: ClassVar[list[str]] = ["number_modes", "mode_index", "standard_mode", "custom_mode", "properties",
                                       "mode_name"]

    def __init__(self, number_modes: int, mode_index: int, standard_mode: int, custom_mode: int, properties: int,
                 mode_name: str) -> None:
        super().__init__(435, "AVAILABLE_MODES")
        self._fieldnames = self.fieldnames
        self.number_modes, self.mode_index, self.standard_mode = number_modes, mode_index, standard_mode
        self.custom_mode, self.properties, self.mode_name = custom_mode, properties, mode_name

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        payload = struct.pack("<IIBBB35s", self.custom_mode, self.properties, self.number_modes, self.mode_index,
                              self.standard_mode, self.mode_name.encode()[:35])
        packed: bytes = self._pack(mav, 134, payload, force_mavlink1=force_mavlink1)
        return packed


def available_modes_message(number_modes: int, mode_index: int, standard_mode: int, custom_mode: int,
                            properties: int, mode_name: str) -> MAVLinkMessage:
    """One AVAILABLE_MODES message (mode_index counts from 1) for `MavCodec.encode`."""
    return _AvailableModesMessage(number_modes, mode_index, standard_mode, custom_mode, properties, mode_name)
