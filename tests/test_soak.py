"""The 20-second soak: the quadruped under scheduled device silences and bus
losses, in real time, in its own process (benchmarks/soak.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SOAK = Path(__file__).resolve().parent.parent / "benchmarks" / "soak.py"


def test_twenty_second_soak(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, str(SOAK), "--duration", "20", "--silent-every", "8", "--down-every", "10",
         "--sample-every", "2"],
        cwd=tmp_path, capture_output=True, text=True, timeout=180,
    )
    summary = json.loads(result.stdout.splitlines()[-1])
    failed = [name for name, ok in summary["checks"].items() if not ok]
    assert result.returncode == 0 and not failed, (failed, result.stdout[-3000:], result.stderr[-3000:])
    assert summary["exceptions_escaped"] == 0 and summary["dispatch_errors"] == 0
    # two silences of fl_knee and one loss of the rear bus happened and were survived
    assert set(summary["checks"]) == {"no_exception_escaped", "no_exception_caught", "memory_flat",
                                      "counters_consistent", "silences_seen_and_recovered",
                                      "bus_losses_reopened", "all_devices_ok_at_end"}
