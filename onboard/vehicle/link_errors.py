"""The errors of the onboard vehicle link's asyncio adapter (`onboard.vehicle.link`)."""

from __future__ import annotations

from onboard.vehicle.link_events import ActionFinished


class LinkError(Exception):
    """Base of the vehicle link's errors."""


class ConnectError(LinkError):
    """The endpoint could not be opened, or no autopilot answered on it."""


class LinkClosedError(LinkError):
    """The transport went away (TCP peer closed, serial device error) or the link was closed."""


class ActionError(LinkError):
    """An action (arm, takeoff, ...) did not succeed; ``result`` says which and why."""

    def __init__(self, result: ActionFinished) -> None:
        super().__init__(f"{result.kind.value}: {result.detail}")
        self.result = result
