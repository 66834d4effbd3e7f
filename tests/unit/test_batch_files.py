"""`skybid batch`'s progress line and its row files (bridge/batch.py's Progress and Recorder), without runs."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

from bridge.batch import Progress, Recorder, read_rows
from bridge.batch_report import COLUMNS, make_row


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_rewrites_one_line_on_a_terminal_and_prints_lines_otherwise() -> None:
    tty, plain = _Tty(), io.StringIO()
    for stream in (tty, plain):
        p = Progress(2, stream)
        p.update()
        p.done, p.running = 1, 1
        p.update("seed 1 ok")
        p.done, p.running = 2, 0
        p.update("seed 2 ok")
        p.update(final=True)
    assert tty.getvalue().count("\n") == 1 and tty.getvalue().endswith("\n")
    assert tty.getvalue().count("\r") == 4 and "2/2 runs" in tty.getvalue().rsplit("\r", 1)[-1]
    lines = plain.getvalue().splitlines()
    assert "\r" not in plain.getvalue() and len(lines) == 3
    assert lines[0].endswith("seed 1 ok") and "1/2 runs" in lines[0] and "2/2 runs" in lines[2]


def test_recorder_writes_every_row_at_once(tmp_path: Path) -> None:
    (tmp_path / "batch.jsonl").write_text('{"seed": 99}\n')  # an earlier batch in the same folder
    rec = Recorder(tmp_path, {"scenario": "x"})
    assert json.loads((tmp_path / "batch.json").read_text()) == {"scenario": "x", "rows": []}
    assert not (tmp_path / "batch.jsonl").exists()
    for seed in (2, 1):
        rec.add(make_row(seed, {"completed": seed == 1, "collisions": 0, "depleted": 0}, exit_code=0, wall_s=1.0,
                         scenario_file=f"v{seed}.toml", out_dir=f"r{seed}"))
        # After each row, all three files already hold it.
        assert read_rows([tmp_path / "batch.jsonl"])[-1]["seed"] == seed
        with open(tmp_path / "batch.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        assert rows[-1]["seed"] == str(seed) and list(rows[0]) == list(COLUMNS)
    doc = json.loads((tmp_path / "batch.json").read_text())
    assert [r["seed"] for r in doc["rows"]] == [1, 2] and [r["status"] for r in doc["rows"]] == ["ok", "FAILED"]
    with open(tmp_path / "batch.jsonl", "a") as f:
        f.write('{"seed": 3, "cut by a k')  # a line cut by a kill is skipped
    assert [r["seed"] for r in read_rows([tmp_path / "batch.jsonl"])] == [2, 1]
