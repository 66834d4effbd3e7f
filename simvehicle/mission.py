"""The vehicle's mission protocol server: the shared core lives in `skybid.missionproto` (the ground bridge
serves missions with it too); this module keeps the simulator's import path."""

from skybid.missionproto import (
    ABORT_S,
    MAX_ITEMS,
    RETRY_S,
    Ack,
    Count,
    MissionItem,
    MissionResult,
    MissionServer,
    Output,
    Replaced,
    RequestItem,
    SendItem,
)

__all__ = ["ABORT_S", "MAX_ITEMS", "RETRY_S", "Ack", "Count", "MissionItem", "MissionResult", "MissionServer",
           "Output", "Replaced", "RequestItem", "SendItem"]
