"""Which ground-station frames need a signature, and checking it (core, no I/O).

Policy of a *signed-only* ground-station link (the default): a frame that commands or changes state is
forwarded only if it is MAVLink 2 signed with the key of the system it addresses and fresh; everything on
`READ_ONLY_MESSAGES` (heartbeats, link timing, read-only requests) passes as it is. It is an allow-list:
a message not named here, including any future one, counts as a command.

Signatures are checked with `skybid.mavcodec.MavCodec` (pymavlink's check): one verifier per key, shared by
every link, so a frame captured on one link and replayed on another is caught too. Freshness is MAVLink's
rule: per stream (link id, sysid, compid) the timestamp must increase, and a new stream's first timestamp may
be at most one minute behind the bridge's clock (`now_unix_s`). Verified frames are forwarded unchanged.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable, Mapping

from skybid.mavcodec import MavCodec, MAVLinkMessage, SigningConfig, raw_frame, signing_timestamp

#: Messages a ground station may send unsigned on any link: liveness, link timing, reads of parameters,
#: missions and logs (download side only), radio status (MAVLink lets radios inject it unsigned).
READ_ONLY_MESSAGES = frozenset({
    "HEARTBEAT", "PING", "TIMESYNC", "RADIO_STATUS", "RADIO",
    "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST",
    "MISSION_REQUEST_LIST", "MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK",
    "LOG_REQUEST_LIST", "LOG_REQUEST_DATA", "LOG_REQUEST_END",
    "AUTOPILOT_VERSION_REQUEST",
})

#: COMMAND_LONG / COMMAND_INT commands that only ask for data (one-shot): REQUEST_MESSAGE (512),
#: REQUEST_PROTOCOL_VERSION (519), REQUEST_AUTOPILOT_CAPABILITIES (520), GET_HOME_POSITION (410),
#: GET_MESSAGE_INTERVAL (510). SET_MESSAGE_INTERVAL (511) is *not* here: it changes the vehicle's streams for
#: every ground station.
READ_ONLY_COMMANDS = frozenset({512, 519, 520, 410, 510})

_V2_MARKER = 0xFD
_IFLAG_SIGNED = 0x01


def needs_signature(msg: MAVLinkMessage) -> bool:
    """True for a frame that commands or changes state (see the module docstring)."""
    kind = msg.get_type()
    if kind in READ_ONLY_MESSAGES:
        return False
    if kind in ("COMMAND_LONG", "COMMAND_INT"):
        return int(msg.command) not in READ_ONLY_COMMANDS
    return True


def is_signed(frame: bytes) -> bool:
    return len(frame) > 2 and frame[0] == _V2_MARKER and bool(frame[2] & _IFLAG_SIGNED)


class Verdict(enum.Enum):
    """What the policy says about one frame for one addressee."""

    READ_ONLY = "read_only"  # passes on any link
    SIGNED = "signed"  # a command signed with the addressee's key, fresh: forwarded unchanged
    UNCHECKED = "unchecked"  # a command on an allow-unsigned link: forwarded as it is, the vehicle decides
    UNSIGNED = "unsigned"  # dropped
    BAD_SIGNATURE = "bad_signature"  # wrong key, replayed or stale: dropped
    NO_KEY = "no_key"  # the bridge holds no key for the addressee: dropped (fail closed)

    @property
    def forwarded(self) -> bool:
        return self in (Verdict.READ_ONLY, Verdict.SIGNED, Verdict.UNCHECKED)


class GroundAuth:
    """The keys of the systems a ground station may command (vehicles and the fleet system), by sysid."""

    def __init__(self, keys: Mapping[int, bytes]) -> None:
        self._verifiers = {sysid: MavCodec(0, 0, SigningConfig(key, sign_outgoing=False))
                           for sysid, key in keys.items()}

    @property
    def sysids(self) -> frozenset[int]:
        return frozenset(self._verifiers)

    def check(self, msg: MAVLinkMessage, target: int, allow_unsigned: bool, now_unix_s: float) -> Verdict:
        """The verdict on a frame addressed to system ``target``."""
        if not needs_signature(msg):
            return Verdict.READ_ONLY
        if allow_unsigned:
            return Verdict.UNCHECKED
        if not is_signed(raw_frame(msg)):
            return Verdict.UNSIGNED
        verifier = self._verifiers.get(target)
        if verifier is None:
            return Verdict.NO_KEY
        return Verdict.SIGNED if self._verify(verifier, raw_frame(msg), now_unix_s) else Verdict.BAD_SIGNATURE

    def broadcast(self, msg: MAVLinkMessage, targets: Iterable[int], allow_unsigned: bool,
                  now_unix_s: float) -> tuple[list[int], Verdict]:
        """Which of ``targets`` get a frame with no (or a 0) target system: all of them for a read-only frame
        or on an allow-unsigned link, else those whose key the command is signed with (each vehicle would
        drop it under any other key). The verdict is the worst case when nobody gets it."""
        if not needs_signature(msg) or allow_unsigned:
            return list(targets), self.check(msg, 0, allow_unsigned, now_unix_s)
        frame = raw_frame(msg)
        if not is_signed(frame):
            return [], Verdict.UNSIGNED
        keyed = [t for t in targets if t in self._verifiers]
        if not keyed:
            return [], Verdict.NO_KEY
        ok = [t for t in keyed if self._verify(self._verifiers[t], frame, now_unix_s)]
        return ok, Verdict.SIGNED if ok else Verdict.BAD_SIGNATURE

    @staticmethod
    def _verify(verifier: MavCodec, frame: bytes, now_unix_s: float) -> bool:
        # pymavlink measures a new stream's age against its own timestamp, which only moves when frames
        # arrive: keep it at the wall clock so a frame captured long ago is stale on a new stream too.
        signing = verifier.mav.signing
        signing.timestamp = max(signing.timestamp, signing_timestamp(now_unix_s))
        return bool(verifier.receive_datagram(frame))
