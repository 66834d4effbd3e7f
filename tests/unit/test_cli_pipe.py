"""A command whose reader goes away (`skybid scenarios | head`) ends quietly, not with a BrokenPipeError."""

from __future__ import annotations

import os
import subprocess
import sys


def test_a_closed_pipe_is_not_an_error() -> None:
    read_end, write_end = os.pipe()
    os.close(read_end)  # the reader is gone before the command writes its first line
    try:
        proc = subprocess.run([sys.executable, "-m", "bridge.cli", "scenarios"], stdout=write_end,
                              stderr=subprocess.PIPE, timeout=60, check=False)
    finally:
        os.close(write_end)
    assert proc.returncode == 0, proc.stderr.decode()
    assert b"BrokenPipeError" not in proc.stderr and b"Traceback" not in proc.stderr
