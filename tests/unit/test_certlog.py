"""The certificate log's line format: every column reads back as written (to its documented precision)."""

from __future__ import annotations

import csv
import io
import math

from onboard.mission.certlog import columns, row_format


def test_a_formatted_row_reads_back_column_by_column() -> None:
    cols = columns(2)
    values: list[float | int] = []
    for k, c in enumerate(cols):
        if c in ("time_boot_ms", "n_active", "qp_used", "saturated", "bypass") or c.startswith("active_"):
            values.append(123456789 if c == "time_boot_ms" else k % 2)
        elif c == "t_s":
            values.append(1234.56789)
        else:
            values.append((-1) ** k * 10.0 ** (k % 9 - 4) * 1.2345678)
    values[cols.index("h_1_m")] = math.nan
    values[cols.index("min_h_drone_m")] = math.inf
    text = ",".join(cols) + "\n" + row_format(2) % tuple(values)
    (back,) = list(csv.DictReader(io.StringIO(text)))
    for c, v in zip(cols, values, strict=True):
        got = float(back[c])
        if math.isnan(v):
            assert math.isnan(got)
        elif c == "t_s":
            assert abs(got - v) <= 5e-5
        else:
            assert got == v or abs(got - v) <= 1e-6 * abs(v), (c, got, v)
