"""benchmarks/per_bus.py (issue 19 item 6) still runs, at a tiny size, with
its worker processes using ``--bus``, and its JSON summary holds what
docs/performance.md quotes. No speed is judged: that is what it prints."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import canplug

BENCHMARK = Path(__file__).resolve().parent.parent / "benchmarks" / "per_bus.py"


def test_per_bus_benchmark_runs_one_process_and_one_per_bus(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, str(BENCHMARK), "--seconds", "0.3", "--repeat", "1", "--start", "2",
         "--max", "2", "--startup", "4"],
        cwd=tmp_path, capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, (result.stdout[-3000:], result.stderr[-3000:])
    lines = result.stdout.splitlines()
    assert str(Path(canplug.__file__).resolve().parent.parent) in lines[0], lines[0]
    summary = json.loads(lines[-1])
    assert summary["benchmark"] == "per_bus" and summary["buses"] == 2
    assert set(summary["most_held"]) == {"one", "per_bus"}
    rows = {row["layout"]: row for row in summary["runs"]}
    assert set(rows) == {"one", "per_bus"}
    assert [p["bus"] for p in rows["one"]["processes"]] == ["all"]
    assert [p["bus"] for p in rows["per_bus"]["processes"]] == ["b0", "b1"]
    for row in rows.values():
        assert row["actuators"] == 4 and row["devices"] == 4
        assert all(p["cycles"] > 0 for p in row["processes"])
        assert row["work_us_p50_best"] is not None and row["work_us_p50_best"] > 0
    assert set(summary["work_fits"]) == {"one", "per_bus"} and "work_ratio" in summary
