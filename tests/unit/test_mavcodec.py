"""MavCodec: framing, resynchronisation, per-cause counters and signing, all in memory."""

from __future__ import annotations

import hashlib
import struct
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # the dialect MavCodec wraps

from skybid.mavcodec import (
    SIGNING_EPOCH_UNIX_S,
    Drop,
    MavCodec,
    SigningConfig,
    raw_frame,
    signing_timestamp,
)

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
MARKERS = (0xFD, 0xFE)
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _client(**kw: Any) -> MavCodec:
    return MavCodec(255, 190, **kw)


def _heartbeat(codec: MavCodec, custom_mode: int = 0) -> bytes:
    return codec.encode(codec.mav.heartbeat_encode(6, 8, 0, custom_mode, 0, 3))


def _dropped(codec: MavCodec) -> dict[Drop, int]:
    return {cause: n for cause, n in codec.stats.dropped.items() if n}


def _v2_frame(msg_id: int, payload: bytes, crc_extra: int, seq: int = 0, flags: int = 0) -> bytes:
    """A hand-made MAVLink 2 frame (any message id, correct CRC for the given CRC_EXTRA)."""
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), flags, 0, seq, 255, 190, msg_id & 0xFFFF, msg_id >> 16)
    crc = mavlink.x25crc(header[1:] + payload)
    crc.accumulate(bytes([crc_extra]))
    return header + payload + struct.pack("<H", crc.crc)


# -- messages for property tests ---------------------------------------------------------------------
finite = st.floats(allow_nan=False, allow_infinity=False, width=32)
any_float = st.floats(width=32)


@st.composite
def messages(draw: st.DrawFn) -> Any:
    kind = draw(st.integers(0, 4))
    m = mavlink
    if kind == 0:
        return m.MAVLink_heartbeat_message(draw(st.integers(0, 40)), draw(st.integers(0, 20)),
                                           draw(st.integers(0, 255)), draw(st.integers(0, 2**32 - 1)),
                                           draw(st.integers(0, 8)), 3)
    if kind == 1:
        return m.MAVLink_command_long_message(draw(st.integers(0, 255)), draw(st.integers(0, 255)),
                                              draw(st.integers(0, 65535)), 0, *draw(st.lists(any_float, min_size=7,
                                                                                          max_size=7)))
    if kind == 2:
        text = draw(st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=50)).encode()
        return m.MAVLink_statustext_message(draw(st.integers(0, 7)), text, 0, 0)
    if kind == 3:
        return m.MAVLink_param_value_message(b"MIS_TAKEOFF_ALT", draw(finite), 9, 23, draw(st.integers(0, 22)))
    return m.MAVLink_mission_item_int_message(1, 1, draw(st.integers(0, 999)), 6, 16, 0, 1, *draw(
        st.lists(finite, min_size=4, max_size=4)), draw(st.integers(-2**31, 2**31 - 1)),
        draw(st.integers(-2**31, 2**31 - 1)), draw(finite), 0)


#: Garbage biased towards what hurts a parser: markers, plausible lengths and flags, known message ids.
garbage_bytes = st.one_of(
    st.binary(max_size=40),
    st.lists(st.sampled_from([0xFD, 0xFE, 0x00, 0x01, 0xFF, 0x21, 0x4C]), max_size=30).map(bytes),
    st.builds(lambda n, f, rest: bytes([0xFD, n, f]) + rest, st.integers(0, 255), st.sampled_from([0, 1]),
              st.binary(min_size=0, max_size=12)),
    st.builds(lambda n, rest: bytes([0xFE, n]) + rest, st.integers(0, 255), st.binary(max_size=8)),
)


def _chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts})
    out: list[bytes] = []
    last = 0
    for p in [*points, len(data)]:
        out.append(data[last:p])
        last = p
    return out


# -- round trips -------------------------------------------------------------------------------------
@FUZZ
@given(st.lists(messages(), min_size=1, max_size=6), st.lists(st.integers(0, 2000), max_size=6))
def test_round_trip_any_chunking(msgs: list[Any], cuts: list[int]) -> None:
    tx, rx = MavCodec(7, 1), _client()
    frames = [tx.encode(m) for m in msgs]
    got = []
    for chunk in _chunks(b"".join(frames), cuts):
        got += rx.receive_data(chunk)
    assert [raw_frame(m) for m in got] == frames
    for sent, m in zip(msgs, got, strict=True):
        assert m.get_type() == sent.get_type()
        assert (m.get_srcSystem(), m.get_srcComponent()) == (7, 1)
        for name in sent.get_fieldnames():
            a, b = getattr(sent, name), getattr(m, name)
            if isinstance(a, float):
                assert struct.pack("<f", a) == struct.pack("<f", b), name  # bit-exact, NaN included
            else:
                assert a == b, name
    assert rx.stats.frames_ok == len(msgs) and _dropped(rx) == {}
    assert tx.stats.frames_sent == len(msgs)


def test_field_values_survive_a_round_trip() -> None:
    tx, rx = MavCodec(3, 1), _client()
    sent = tx.mav.command_long_encode(1, 1, 400, 0, 1.0, 21196.0, float("nan"), 0, 0, 0, 7.5)
    (got,) = rx.receive_data(tx.encode(sent))
    assert (got.command, got.param1, got.param2, got.param7) == (400, 1.0, 21196.0, 7.5)
    assert got.param3 != got.param3  # NaN survives


def test_sequence_numbers_increment_and_wrap() -> None:
    tx, rx = MavCodec(1, 1), _client()
    seqs = [rx.receive_data(_heartbeat(tx))[0].get_seq() for _ in range(258)]
    assert seqs[:3] == [0, 1, 2] and seqs[255:] == [255, 0, 1]


def test_mavlink1_frames_are_parsed() -> None:
    tx, rx = MavCodec(4, 1), _client()
    frame = tx.mav.heartbeat_encode(2, 3, 81, 4, 3, 3).pack(tx.mav, force_mavlink1=True)
    assert frame[0] == 0xFE
    (msg,) = rx.receive_data(b"\x00junk" + frame + _heartbeat(tx))[:1]
    assert (msg.get_type(), msg.custom_mode, msg.get_srcSystem()) == ("HEARTBEAT", 4, 4)
    assert rx.stats.frames_ok == 2


# -- hostile input -----------------------------------------------------------------------------------
@FUZZ
@given(st.binary(max_size=600), st.lists(st.integers(0, 600), max_size=5))
def test_random_bytes_never_raise_nor_invent_messages(data: bytes, cuts: list[int]) -> None:
    for mode in ("stream", "datagram"):
        rx = _client()
        for chunk in _chunks(data, cuts):
            out = rx.receive_data(chunk) if mode == "stream" else rx.receive_datagram(chunk)
            assert out == [] or all(isinstance(m, mavlink.MAVLink_message) for m in out)
        # Random bytes may contain a frame only by a 2^-16 CRC accident; none of ours should appear.
        assert rx.stats.frames_ok <= 1


@FUZZ
@given(st.lists(st.tuples(garbage_bytes, messages()), min_size=1, max_size=6), garbage_bytes,
       st.lists(st.integers(0, 3000), max_size=6))
def test_every_valid_frame_survives_interleaved_garbage(pairs: list[tuple[bytes, Any]], tail: bytes,
                                                        cuts: list[int]) -> None:
    tx, rx = MavCodec(9, 1), _client()
    stream, frames = b"", []
    for junk, msg in pairs:
        frame = tx.encode(msg)
        frames.append(frame)
        stream += junk + frame
    # A false marker near the end may wait for up to 280 bytes; filler without markers completes it.
    stream += tail + bytes(300)
    got = []
    for chunk in _chunks(stream, cuts):
        got += rx.receive_data(chunk)
    raw = [raw_frame(m) for m in got]
    assert raw == frames, "a valid frame was lost or a wrong one produced"


@FUZZ
@given(st.lists(messages(), min_size=2, max_size=5), st.data())
def test_truncated_flipped_and_oversized_frames_do_not_hide_the_next_ones(msgs: list[Any], data: st.DataObject) -> None:
    tx, rx = MavCodec(9, 1), _client()
    frames = [tx.encode(m) for m in msgs]
    good, stream = [], b""
    for frame in frames:
        damage = data.draw(st.sampled_from(["none", "truncate", "crc", "length", "payload"]))
        if damage == "none":
            good.append(frame)
            stream += frame
        elif damage == "truncate":
            stream += frame[:data.draw(st.integers(1, len(frame) - 1))]
        elif damage == "crc":
            i = len(frame) - data.draw(st.sampled_from([1, 2]))
            stream += frame[:i] + bytes([frame[i] ^ data.draw(st.integers(1, 255))]) + frame[i + 1:]
        elif damage == "length":
            stream += frame[:1] + bytes([min(255, frame[1] + data.draw(st.integers(1, 255)))]) + frame[2:]
        else:
            i = data.draw(st.integers(10, len(frame) - 3))
            stream += frame[:i] + bytes([frame[i] ^ 0x55]) + frame[i + 1:]
    got = rx.receive_data(stream + bytes(300))
    assert [raw_frame(m) for m in got] == good


def test_false_marker_with_unknown_message_id_does_not_swallow_a_frame() -> None:
    # 0xFD, length 5, no flags, then an id no dialect has: 17 bytes "long", reaching into the heartbeat.
    tx, rx = MavCodec(1, 1), _client()
    fake = bytes([0xFD, 5, 0, 0, 0, 1, 1, 0xEE, 0xEE, 0xEE])
    frame = _heartbeat(tx)
    assert [raw_frame(m) for m in rx.receive_data(fake + frame + bytes(30))] == [frame]


def test_datagram_leftovers_are_dropped() -> None:
    tx, rx = MavCodec(1, 1), _client()
    first, second = _heartbeat(tx), _heartbeat(tx)
    got = rx.receive_datagram(first + second[:12])
    assert [raw_frame(m) for m in got] == [first]
    assert rx.stats.dropped[Drop.BAD_HEADER] == 1
    # The truncated rest of the previous datagram must not glue onto the next datagram.
    third = _heartbeat(tx)
    assert [raw_frame(m) for m in rx.receive_datagram(third)] == [third]
    assert rx.receive_datagram(b"") == []


def test_datagram_with_a_false_marker_before_a_frame_still_yields_the_frame() -> None:
    tx, rx = MavCodec(1, 1), _client()
    frame = _heartbeat(tx)
    # "0xFD 0xFF 0x00" claims 267 bytes, more than the datagram holds: it cannot be a frame.
    assert [raw_frame(m) for m in rx.receive_datagram(b"\xfd\xff\x00" + frame)] == [frame]
    assert rx.stats.dropped[Drop.BAD_HEADER] == 1


@FUZZ
@given(st.lists(st.tuples(garbage_bytes, messages()), min_size=1, max_size=5), garbage_bytes)
def test_datagram_mode_recovers_every_frame_of_a_datagram(pairs: list[tuple[bytes, Any]], tail: bytes) -> None:
    tx, rx = MavCodec(9, 1), _client()
    frames = [tx.encode(msg) for _, msg in pairs]
    datagram = b"".join(junk + frame for (junk, _), frame in zip(pairs, frames, strict=True)) + tail
    assert [raw_frame(m) for m in rx.receive_datagram(datagram)] == frames
    nxt = _heartbeat(tx)
    assert [raw_frame(m) for m in rx.receive_datagram(nxt)] == [nxt]  # nothing carried over


def test_stream_mode_keeps_a_partial_frame_for_later() -> None:
    tx, rx = MavCodec(1, 1), _client()
    frame = _heartbeat(tx)
    assert rx.receive_data(frame[:5]) == []
    assert [raw_frame(m) for m in rx.receive_data(frame[5:])] == [frame]
    assert _dropped(rx) == {}


# -- counters by cause -------------------------------------------------------------------------------
def _marker_free_heartbeat(tx: MavCodec) -> bytes:
    """A heartbeat with no marker byte after its start, even with the last CRC bit flipped."""
    for mode in range(1000):
        frame = _heartbeat(tx, custom_mode=mode)
        if not any(b in MARKERS for b in frame[1:]) and frame[-1] ^ 0x01 not in MARKERS:
            return frame
    raise AssertionError("no marker-free heartbeat")


def test_counts_garbage_bytes() -> None:
    rx = _client()
    rx.receive_data(b"Init Gyro***\n")
    assert _dropped(rx) == {Drop.GARBAGE: 13}
    assert rx.stats.frames_dropped == 0  # garbage is bytes, not frames


def test_counts_a_bad_crc_once_and_rescans_its_bytes() -> None:
    tx, rx = MavCodec(1, 1), _client()
    frame = bytearray(_marker_free_heartbeat(tx))
    frame[-1] ^= 0x01
    good = _heartbeat(tx)
    assert [raw_frame(m) for m in rx.receive_data(bytes(frame) + good)] == [good]
    assert _dropped(rx) == {Drop.BAD_CRC: 1, Drop.GARBAGE: len(frame) - 1}
    assert rx.stats.frames_dropped == 1 and rx.stats.frames_ok == 1


def test_counts_an_impossible_header() -> None:
    tx, rx = MavCodec(1, 1), _client()
    frame = bytearray(_marker_free_heartbeat(tx))
    frame[2] = 0x02  # an incompatibility flag nobody defines
    rx.receive_data(bytes(frame))
    assert _dropped(rx) == {Drop.BAD_HEADER: 1, Drop.GARBAGE: len(frame) - 1}


def test_counts_an_unknown_message_once() -> None:
    rx = _client()
    payload = bytes(range(1, 9))
    frame = _v2_frame(0x3FFFF0, payload, 0)
    assert rx.receive_data(frame) == []
    assert _dropped(rx) == {Drop.UNKNOWN_MESSAGE: 1}
    assert rx.stats.as_dict()["unknown_message"] == 1


def test_as_dict_lists_every_cause() -> None:
    rx = _client()
    d = rx.stats.as_dict()
    assert set(d) == {"frames_ok", "frames_sent", *(c.value for c in Drop)}


# -- signing -----------------------------------------------------------------------------------------
T0 = signing_timestamp(1.7e9)


def _signed_pair(accept_unsigned: bool = False, tx_key: bytes = KEY,
                 tx_ts: int = T0) -> tuple[MavCodec, MavCodec]:
    tx = MavCodec(255, 190, SigningConfig(tx_key, link_id=3, initial_timestamp=tx_ts))
    rx = MavCodec(1, 1, SigningConfig(KEY, initial_timestamp=T0, accept_unsigned=accept_unsigned))
    return tx, rx


def test_signing_timestamp_units() -> None:
    assert signing_timestamp(SIGNING_EPOCH_UNIX_S) == 0
    assert signing_timestamp(SIGNING_EPOCH_UNIX_S + 1.5) == 150_000
    assert signing_timestamp(0.0) == 0


def test_signing_key_must_be_32_bytes() -> None:
    with pytest.raises(ValueError, match="32 bytes"):
        SigningConfig(b"short")


def test_right_key_is_accepted_and_signed_frames_are_marked() -> None:
    tx, rx = _signed_pair()
    frame = _heartbeat(tx)
    assert frame[2] & 0x01 and len(frame) == 21 + 13
    (msg,) = rx.receive_data(frame)
    assert msg._signed and rx.signing_enabled
    assert _dropped(rx) == {}


def test_unsigned_rejected_when_signing_is_required() -> None:
    _, rx = _signed_pair()
    assert rx.receive_data(_heartbeat(_client())) == []
    assert _dropped(rx) == {Drop.UNSIGNED: 1}


def test_mavlink1_cannot_be_signed_so_it_is_unsigned() -> None:
    _, rx = _signed_pair()
    plain = _client()
    assert rx.receive_data(plain.mav.heartbeat_encode(6, 8, 0, 0, 0, 3).pack(plain.mav, force_mavlink1=True)) == []
    assert _dropped(rx) == {Drop.UNSIGNED: 1}


def test_unsigned_accepted_when_allowed() -> None:
    _, rx = _signed_pair(accept_unsigned=True)
    assert len(rx.receive_data(_heartbeat(_client()))) == 1


def test_unsigned_accepted_for_listed_message_ids_only() -> None:
    rx = MavCodec(1, 1, SigningConfig(KEY, initial_timestamp=T0), accept_unsigned_ids=frozenset({109}))
    plain = _client()
    radio = plain.encode(plain.mav.radio_status_encode(1, 2, 3, 4, 5, 6, 7))
    assert [m.get_type() for m in rx.receive_data(radio + _heartbeat(plain))] == ["RADIO_STATUS"]
    assert _dropped(rx) == {Drop.UNSIGNED: 1}


@pytest.mark.parametrize("accept_unsigned", [False, True])
def test_wrong_key_is_a_bad_signature_even_when_unsigned_is_accepted(accept_unsigned: bool) -> None:
    tx, rx = _signed_pair(accept_unsigned=accept_unsigned, tx_key=OTHER_KEY)
    assert rx.receive_data(_heartbeat(tx)) == []
    assert _dropped(rx) == {Drop.BAD_SIGNATURE: 1}


def test_tampered_signed_frame_is_a_bad_signature() -> None:
    tx, rx = _signed_pair()
    frame = bytearray(_heartbeat(tx))
    frame[-1] ^= 0xFF  # last signature byte: the CRC still matches
    assert rx.receive_data(bytes(frame)) == []
    assert _dropped(rx) == {Drop.BAD_SIGNATURE: 1}


def test_replayed_signed_frame_is_rejected() -> None:
    tx, rx = _signed_pair()
    frame = _heartbeat(tx)
    assert len(rx.receive_data(frame)) == 1
    assert rx.receive_data(frame) == []
    assert _dropped(rx) == {Drop.BAD_SIGNATURE: 1}
    assert len(rx.receive_data(_heartbeat(tx))) == 1  # the stream itself goes on


def test_stale_new_stream_is_rejected() -> None:
    tx, rx = _signed_pair(tx_ts=T0 - 61 * 100_000)  # more than a minute behind the receiver
    assert rx.receive_data(_heartbeat(tx)) == []
    assert _dropped(rx) == {Drop.BAD_SIGNATURE: 1}


def test_forged_frame_with_a_future_timestamp_does_not_lock_out_the_real_stream() -> None:
    tx, rx = _signed_pair()
    # Same link id and ids as the real sender, wrong key, timestamp one hour ahead.
    forger = MavCodec(255, 190, SigningConfig(OTHER_KEY, link_id=3, initial_timestamp=T0 + 3600 * 100_000))
    assert rx.receive_data(_heartbeat(forger)) == []
    assert len(rx.receive_data(_heartbeat(tx))) == 1
    assert _dropped(rx) == {Drop.BAD_SIGNATURE: 1}


def test_receiver_without_key_accepts_signed_frames() -> None:
    tx, _ = _signed_pair()
    rx = _client()
    assert len(rx.receive_data(_heartbeat(tx))) == 1 and not rx.signing_enabled


def test_outgoing_signature_is_the_mavlink2_one() -> None:
    tx, _ = _signed_pair()
    frame = _heartbeat(tx)
    link_id, ts = frame[-13], int.from_bytes(frame[-12:-6], "little")
    assert (link_id, ts) == (3, T0)
    assert frame[-6:] == hashlib.sha256(KEY + frame[:-6]).digest()[:6]
    assert int.from_bytes(_heartbeat(tx)[-12:-6], "little") == T0 + 1  # timestamps increase per frame
