"""The performance benchmarks of issue 13 still run, against the canplug this
environment installed, and their JSON summaries hold every figure
docs/performance.md quotes. Tiny sizes, and no timing is judged: a test
never asserts a speed (that is what the benchmarks print)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

import canplug

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"


def _run(script: str, *args: str, cwd: Path) -> tuple[list[str], dict[str, Any]]:
    result = subprocess.run([sys.executable, str(BENCHMARKS / script), *args], cwd=cwd,
                            capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, (result.stdout[-3000:], result.stderr[-3000:])
    lines = result.stdout.splitlines()
    # the first line says which canplug was measured: the one these tests import
    assert str(Path(canplug.__file__).resolve().parent.parent) in lines[0], lines[0]
    summary: dict[str, Any] = json.loads(lines[-1])
    return lines, summary


def test_codec_benchmark_covers_every_message_class(tmp_path: Path) -> None:
    _, summary = _run("codec.py", "--iterations", "20", "--rounds", "1", cwd=tmp_path)
    assert summary["benchmark"] == "codec"
    for case in ("mit_command", "mit_reply", "odrive_setpoint", "odrive_encoder", "fd64", "mux"):
        for op in ("decode", "encode_strict", "encode_non_strict"):
            row = summary[f"{case}_{op}"]
            assert row["cantools_us"] > 0 and row["canplug_us"] > 0, (case, op, row)
            assert row["ratio"] == pytest.approx(row["cantools_us"] / row["canplug_us"])


def test_burst_benchmark_drains_the_whole_backlog(tmp_path: Path) -> None:
    # burst.py itself asserts every queued frame was counted and every device received
    _, summary = _run("burst.py", "--frames", "3000", "--repeat", "1", cwd=tmp_path)
    assert summary["frames"] == 3000
    for key in ("hand_fps", "default_fps", "raised_fps", "longest_read_us"):
        assert summary[key] > 0, key
    assert summary["reads"] >= 1


def test_cycle_benchmark_measures_both_layouts_and_many(tmp_path: Path) -> None:
    _, summary = _run("cycle.py", "--devices", "1,8", "--cycles", "30", "--repeat", "1",
                      "--many", "8", "--hold-seconds", "0.2", cwd=tmp_path)
    layouts = {(row["layout"], row["devices"]) for row in summary["per_cycle"]}
    assert layouts == {("one bus", 1), ("one bus", 8), ("4 per bus", 1), ("4 per bus", 8)}
    for row in summary["per_cycle"]:
        assert row["hand_us"] > 0 and row["lean_us"] > 0 and row["canplug_us"] > 0, row
    many = summary["many"]
    assert many["devices"] == 8
    assert {"hand", "lean", "canplug"} <= set(many)
    assert many["canplug"]["rate_hz"] > 0


def test_masked_benchmark_measures_the_three_routings(tmp_path: Path) -> None:
    # masked.py itself asserts every queued frame was decoded by its motor
    _, summary = _run("masked.py", "--frames", "800", "--repeat", "1", cwd=tmp_path)
    assert summary["benchmark"] == "masked" and summary["frames"] == 800
    for key in ("plain_fps", "fixed_fps", "masked_fps", "take_plain_us", "take_fixed_us",
                "take_masked_us"):
        assert summary[key] > 0, key
    assert summary["id_fields_us"] == summary["take_fixed_us"] - summary["take_plain_us"]


def test_foxglove_benchmark_compares_on_and_off_with_a_client(tmp_path: Path) -> None:
    pytest.importorskip("foxglove", reason="foxglove-sdk (the foxglove extra) is not installed")
    pytest.importorskip("websockets", reason="the websockets package is not installed")
    _, summary = _run("foxglove.py", "--duration", "0.5", "--repeats", "1", "--configs", "arm4",
                      cwd=tmp_path)
    assert summary["benchmark"] == "foxglove"
    arm = summary["results"]["arm4"]
    assert arm["rate_off_hz"] > 0 and arm["rate_on_hz"] > 0
    assert arm["ratio_rate"] == pytest.approx(arm["rate_on_hz"] / arm["rate_off_hz"])
    run = arm["runs"]["on"][0]
    assert run["subscribed"] and run["messages"]["/robot_joint_states"] > 0
