"""benchmarks/ros2.py still runs, at tiny sizes, and its JSON summary holds
every figure docs/ros2.md quotes. No speed is judged: that is what the
benchmark prints."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("cyclonedds", reason="the ros2 extra (cyclonedds) is not installed")
pytest.importorskip("cantools", reason="the benchmark decodes the command frames with cantools")

import canplug  # noqa: E402

BENCHMARK = Path(__file__).resolve().parent.parent / "benchmarks" / "ros2.py"


def test_ros2_benchmark_measures_the_loop_and_the_latencies(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, str(BENCHMARK), "--seconds", "0.5", "--latency-seconds", "1.5",
         "--configs", "arm4", "--modes", "off,inline", "--latency-modes", "inline",
         "--repeat", "1"],
        cwd=tmp_path, capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, (result.stdout[-3000:], result.stderr[-3000:])
    lines = result.stdout.splitlines()
    assert str(Path(canplug.__file__).resolve().parent.parent) in lines[0], lines[0]
    summary = json.loads(lines[-1])
    assert summary["benchmark"] == "ros2"
    loop = {(row["config"], row["mode"]): row for row in summary["loop"]}
    assert set(loop) == {("arm4", "off"), ("arm4", "inline")}
    for row in loop.values():
        assert row["cycles"] > 0 and row["rate_hz"] > 0 and "period_p99_us" in row
    assert loop[("arm4", "inline")]["update_p50_us"] is not None
    (latency,) = summary["latency"]
    assert latency["mode"] == "inline" and latency["commands_written"] > 0
    for key in ("command_to_frame", "feedback_frame_to_subscriber", "read_to_subscriber"):
        assert latency[key]["n"] > 0 and latency[key]["p50_ms"] is not None, key
