"""The certificate log: one CSV row per control step with the tracking state and the safety certificate.

Columns (ENU metres, seconds): ``t_s`` (mission time), ``time_boot_ms``, position ``x_m y_m z_m``, velocity
``vx_m_s vy_m_s vz_m_s``, the mission reference ``ref_x_m ref_y_m ref_z_m``, tracking error ``err_m``
(against the mission reference, not a bent one), the command ``ax_m_s2 ay_m_s2 az_m_s2``, Lyapunov
``V`` and ``V_dot`` (design model), ``min_h_m`` over all rows, ``n_active`` rows, flags ``qp_used``,
``saturated``, ``bypass``, then per static obstacle j ``h_<j>_m``, ``beta_<j>_m_s``, ``c_<j>_m_s2``,
``active_<j>``, and ``min_h_drone_m`` over the rows of other drones.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import IO, Any

from onboard.control.barriers import RowKind
from onboard.control.certificate import ControlOutput
from onboard.control.gains import VehicleState
from onboard.control.reference import Reference


def columns(n_obstacles: int) -> list[str]:
    cols = ["t_s", "time_boot_ms", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s", "ref_x_m", "ref_y_m",
            "ref_z_m", "err_m", "ax_m_s2", "ay_m_s2", "az_m_s2", "V", "V_dot", "min_h_m", "n_active", "qp_used",
            "saturated", "bypass"]
    for j in range(n_obstacles):
        cols += [f"h_{j}_m", f"beta_{j}_m_s", f"c_{j}_m_s2", f"active_{j}"]
    return [*cols, "min_h_drone_m"]


_INT_COLUMNS = {"time_boot_ms", "n_active", "qp_used", "saturated", "bypass"}


def row_format(n_obstacles: int) -> str:
    """A %-format for one CSV line of `row`: integers as such, time to 0.1 ms, the rest to 7 significant
    digits (csv.writer's shortest-repr floats cost 6x more, a noticeable part of a lockstep tick)."""
    def fmt(col: str) -> str:
        if col == "t_s":
            return "%.4f"
        return "%d" if col in _INT_COLUMNS or col.startswith("active_") else "%.7g"
    return ",".join(fmt(c) for c in columns(n_obstacles)) + "\n"


def row(t_s: float, time_boot_ms: int, state: VehicleState, ref: Reference, out: ControlOutput,
        n_obstacles: int) -> list[Any]:
    """One log row (pure)."""
    p, v, r = state.pos_enu_m, state.vel_enu_m_s, ref.pos_enu_m
    cert = out.certificate
    obstacle_cols: list[Any] = [math.nan, math.nan, math.nan, 0] * n_obstacles
    min_h_drone = math.inf
    for k, kind in enumerate(cert.row_kinds):
        if kind is RowKind.SPHERE and cert.row_sources[k] < n_obstacles:
            j = cert.row_sources[k]
            obstacle_cols[4 * j:4 * j + 4] = [cert.h_m[k], cert.beta_m_s[k], cert.conflict_m_s2[k],
                                              int(cert.active[k])]
        elif kind is RowKind.AGENT:
            min_h_drone = min(min_h_drone, cert.h_m[k])
    a = out.acc_enu_m_s2
    return [round(t_s, 4), time_boot_ms, *p, *v, *r, math.dist(p, r), *a, cert.lyapunov_v, cert.lyapunov_v_dot,
            cert.min_h_m, sum(cert.active), int(cert.qp_used), int(cert.saturated), int(cert.bypass_active),
            *obstacle_cols, min_h_drone]


class CertificateLog:
    """Writes `row`s to ``path`` (adapter)."""

    def __init__(self, path: Path, n_obstacles: int) -> None:
        self.n_obstacles = n_obstacles
        self._file: IO[str] = open(path, "w", newline="")  # noqa: SIM115 - closed in close()
        csv.writer(self._file).writerow(columns(n_obstacles))
        self._format = row_format(n_obstacles)

    def write(self, t_s: float, time_boot_ms: int, state: VehicleState, ref: Reference, out: ControlOutput) -> None:
        self._file.write(self._format % tuple(row(t_s, time_boot_ms, state, ref, out, self.n_obstacles)))

    def close(self) -> None:
        self._file.close()
