"""The mission server state machine: upload, retries, abort, download, clear, mission types, legacy items."""

from __future__ import annotations

import pytest

from skybid.missionproto import (
    ABORT_S,
    MAX_ITEMS,
    RETRY_S,
    Ack,
    Count,
    MissionItem,
    MissionResult,
    MissionServer,
    Replaced,
    RequestItem,
    SendItem,
)

GCS = (255, 190)
OTHER = (245, 190)


def _item(seq: int, mission_type: int = 0, command: int = 16) -> MissionItem:
    return MissionItem(seq, 6, command, int(seq == 0), 1, 0.0, 0.0, 0.0, 0.0, 473977420 + seq, 85455940, 10.0 + seq,
                       mission_type)


def _upload(server: MissionServer, items: list[MissionItem], mission_type: int = 0, now: float = 0.0) -> list[object]:
    out: list[object] = list(server.on_count(GCS, len(items), mission_type, now))
    for it in items:
        out = list(server.on_item(GCS, it, now, legacy=False))
    return out


def test_upload_in_order() -> None:
    s = MissionServer()
    items = [_item(i) for i in range(3)]
    assert s.on_count(GCS, 3, 0, 0.0) == [RequestItem(0, 0, False, GCS)]
    assert s.on_item(GCS, items[0], 0.01, legacy=False) == [RequestItem(1, 0, False, GCS)]
    assert s.on_item(GCS, items[1], 0.02, legacy=False) == [RequestItem(2, 0, False, GCS)]
    assert s.items == []  # the old mission stays until the upload completes
    assert s.on_item(GCS, items[2], 0.03, legacy=False) == [Ack(MissionResult.ACCEPTED, 0, GCS), Replaced(0)]
    assert s.items == items
    assert s.tick(10.0) == []  # nothing pending any more


def test_out_of_order_item_is_ignored_and_the_wanted_one_requested_again() -> None:
    s = MissionServer()
    s.on_count(GCS, 3, 0, 0.0)
    assert s.on_item(GCS, _item(1), 0.0, legacy=False) == [RequestItem(0, 0, False, GCS)]
    s.on_item(GCS, _item(0), 0.0, legacy=False)
    assert s.on_item(GCS, _item(0), 0.0, legacy=False) == [RequestItem(1, 0, False, GCS)]  # duplicate
    assert s.on_item(GCS, _item(2), 0.0, legacy=False) == [RequestItem(1, 0, False, GCS)]
    s.on_item(GCS, _item(1), 0.0, legacy=False)
    s.on_item(GCS, _item(2), 0.0, legacy=False)
    assert [it.seq for it in s.items] == [0, 1, 2]


def test_retries_after_retry_s() -> None:
    s = MissionServer()
    s.on_count(GCS, 2, 0, 0.0)
    assert s.tick(RETRY_S - 0.01) == []
    assert s.tick(RETRY_S) == [RequestItem(0, 0, False, GCS)]
    assert s.tick(RETRY_S + 0.01) == []
    s.on_item(GCS, _item(0), 0.3, legacy=False)
    assert s.tick(0.3 + RETRY_S - 0.01) == []
    assert s.tick(0.3 + RETRY_S) == [RequestItem(1, 0, False, GCS)]


def _run_ticks(s: MissionServer, start: float, end: float, dt: float = 0.01) -> list[tuple[float, object]]:
    out: list[tuple[float, object]] = []
    for k in range(round((end - start) / dt)):
        now = start + (k + 1) * dt
        out += [(now, o) for o in s.tick(now)]
    return out


def test_silent_client_is_aborted_after_abort_s() -> None:
    s = MissionServer()
    s.on_count(GCS, 2, 0, 0.0)
    outs = _run_ticks(s, 0.0, ABORT_S + 2.0)  # the server ticks at 100 Hz, as the world does
    retries = [t for t, o in outs if isinstance(o, RequestItem)]
    acks = [(t, o) for t, o in outs if isinstance(o, Ack)]
    assert len(retries) == pytest.approx(ABORT_S / RETRY_S, abs=1)
    assert len(acks) == 1
    t_abort, ack = acks[0]
    assert ack == Ack(MissionResult.OPERATION_CANCELLED, 0, GCS)
    assert ABORT_S <= t_abort <= ABORT_S + RETRY_S
    assert all(t < t_abort for t in retries)
    # A late item belongs to an upload that is gone; the old mission is untouched.
    assert s.on_item(GCS, _item(0), 8.0, legacy=False) == [Ack(MissionResult.OPERATION_CANCELLED, 0, GCS)]
    assert s.items == []


def test_slow_but_steady_upload_is_not_aborted() -> None:
    s = MissionServer()
    n = 8
    s.on_count(GCS, n, 0, 0.0)
    for i in range(n):  # one item a second: 8 s in total, never 5 s of silence
        outs = _run_ticks(s, float(i), float(i) + 1.0)
        assert not any(isinstance(o, Ack) for _, o in outs)
        s.on_item(GCS, _item(i), float(i) + 1.0, legacy=False)
    assert len(s.items) == n


def test_download() -> None:
    s = MissionServer()
    items = [_item(i) for i in range(2)]
    _upload(s, items)
    assert s.on_request_list(GCS, 0) == [Count(2, 0, GCS)]
    assert s.on_request(GCS, 1, 0, legacy=False) == [SendItem(items[1], False, GCS)]
    assert s.on_request(GCS, 2, 0, legacy=False) == [Ack(MissionResult.INVALID_SEQUENCE, 0, GCS)]
    assert s.on_request(GCS, -1, 0, legacy=False) == [Ack(MissionResult.INVALID_SEQUENCE, 0, GCS)]


def test_download_of_an_empty_mission() -> None:
    assert MissionServer().on_request_list(GCS, 0) == [Count(0, 0, GCS)]


def test_clear() -> None:
    s = MissionServer()
    _upload(s, [_item(0)])
    _upload(s, [_item(0, mission_type=1)], mission_type=1)
    assert s.on_clear(GCS, 0) == [Ack(MissionResult.ACCEPTED, 0, GCS), Replaced(0)]
    assert s.items == [] and len(s.missions[1]) == 1
    out = s.on_clear(GCS, 255)  # MAV_MISSION_TYPE_ALL
    assert out[0] == Ack(MissionResult.ACCEPTED, 255, GCS)
    assert set(out[1:]) == {Replaced(0), Replaced(1), Replaced(2)}
    assert all(m == [] for m in s.missions.values())


def test_clear_during_upload_cancels_it() -> None:
    s = MissionServer()
    s.on_count(GCS, 2, 0, 0.0)
    s.on_clear(GCS, 0)
    assert s.tick(1.0) == []


def test_count_zero_is_acknowledged_at_once_and_clears() -> None:
    s = MissionServer()
    _upload(s, [_item(0), _item(1)])
    assert s.on_count(GCS, 0, 0, 1.0) == [Ack(MissionResult.ACCEPTED, 0, GCS), Replaced(0)]
    assert s.items == []


def test_mission_types_are_separate() -> None:
    s = MissionServer()
    mission = [_item(0), _item(1)]
    fence = [_item(0, 1, command=5001)]
    rally = [_item(0, 2, command=5100), _item(1, 2, command=5100)]
    _upload(s, mission)
    assert _upload(s, fence, mission_type=1)[-1] == Replaced(1)
    assert _upload(s, rally, mission_type=2)[-1] == Replaced(2)
    assert (s.items, s.missions[1], s.missions[2]) == (mission, fence, rally)
    assert s.on_request_list(GCS, 2) == [Count(2, 2, GCS)]
    assert s.on_request(GCS, 0, 1, legacy=False) == [SendItem(fence[0], False, GCS)]


def test_item_of_the_wrong_type_during_an_upload_is_denied() -> None:
    s = MissionServer()
    s.on_count(GCS, 1, 0, 0.0)
    assert s.on_item(GCS, _item(0, mission_type=1), 0.0, legacy=False) == [Ack(MissionResult.DENIED, 1, GCS)]
    assert s.on_item(GCS, _item(0), 0.0, legacy=False)[0] == Ack(MissionResult.ACCEPTED, 0, GCS)


def test_item_from_another_client_does_not_disturb_an_upload() -> None:
    s = MissionServer()
    s.on_count(GCS, 1, 0, 0.0)
    assert s.on_item(OTHER, _item(0), 0.0, legacy=False) == [Ack(MissionResult.DENIED, 0, OTHER)]
    assert s.on_item(GCS, _item(0), 0.0, legacy=False)[0] == Ack(MissionResult.ACCEPTED, 0, GCS)


@pytest.mark.parametrize("mission_type", [3, 254])
def test_unsupported_mission_types(mission_type: int) -> None:
    s = MissionServer()
    want = [Ack(MissionResult.UNSUPPORTED, mission_type, GCS)]
    assert s.on_count(GCS, 1, mission_type, 0.0) == want
    assert s.on_request_list(GCS, mission_type) == want
    assert s.on_request(GCS, 0, mission_type, legacy=False) == want
    assert s.on_clear(GCS, mission_type) == want


def test_too_many_items() -> None:
    assert MissionServer().on_count(GCS, MAX_ITEMS + 1, 0, 0.0) == [Ack(MissionResult.NO_SPACE, 0, GCS)]


def test_legacy_upload_requests_legacy_items() -> None:
    s = MissionServer()
    assert s.on_count(GCS, 2, 0, 0.0, legacy=True) == [RequestItem(0, 0, True, GCS)]
    assert s.on_item(GCS, _item(0), 0.0, legacy=True) == [RequestItem(1, 0, True, GCS)]
    assert s.tick(1.0) == [RequestItem(1, 0, True, GCS)]


def test_client_that_answers_with_legacy_items_gets_legacy_requests() -> None:
    s = MissionServer()
    s.on_count(GCS, 3, 0, 0.0)
    assert s.on_item(GCS, _item(0), 0.0, legacy=True) == [RequestItem(1, 0, True, GCS)]
    assert s.on_item(GCS, _item(1), 0.0, legacy=False) == [RequestItem(2, 0, True, GCS)]  # stays legacy


def test_legacy_download() -> None:
    s = MissionServer()
    _upload(s, [_item(0)])
    assert s.on_request(GCS, 0, 0, legacy=True) == [SendItem(_item(0), True, GCS)]


def test_new_count_restarts_an_upload() -> None:
    s = MissionServer()
    s.on_count(GCS, 3, 0, 0.0)
    s.on_item(GCS, _item(0), 0.0, legacy=False)
    assert s.on_count(GCS, 1, 0, 0.1) == [RequestItem(0, 0, False, GCS)]
    assert s.on_item(GCS, _item(0), 0.2, legacy=False)[0] == Ack(MissionResult.ACCEPTED, 0, GCS)
    assert len(s.items) == 1
