"""One line per event on stdout, ``key=value`` pairs that journald and grep like::

    t=12.340 drone=1 event=takeoff alt_m=5.0

``t`` is vehicle time (s) when known. A JSON-lines copy can go to a file for the launcher.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import IO, Any


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.3f}"
    text = str(value)
    return f'"{text}"' if (" " in text or not text) else text


class EventLog:
    def __init__(self, drone_id: int, json_path: Path | None = None, stream: IO[str] | None = None) -> None:
        self.drone_id = drone_id
        self.stream = stream if stream is not None else sys.stdout
        self._json: IO[str] | None = open(json_path, "w") if json_path is not None else None  # noqa: SIM115

    def __call__(self, event: str, t_s: float | None = None, **fields: Any) -> None:
        head = f"t={t_s:.3f} " if t_s is not None else ""
        body = " ".join(f"{k}={_fmt(v)}" for k, v in fields.items())
        print(f"{head}drone={self.drone_id} event={event}{' ' + body if body else ''}", file=self.stream, flush=True)
        if self._json is not None:
            record = {"t_s": None if t_s is None else round(t_s, 4), "drone": self.drone_id, "event": event, **fields}
            self._json.write(json.dumps(record, default=str) + "\n")
            self._json.flush()

    def close(self) -> None:
        if self._json is not None:
            self._json.close()
            self._json = None
