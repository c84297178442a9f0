"""Encode/decode cost of one frame per message class: cantools (baseline)
against canplug's precompiled MessageCodec, interleaved in one run.

The classes: 8-byte integer (the MIT command and reply: 12- and 16-bit
fields, big-endian packed), 8-byte float32 (the ODrive position setpoint and
encoder estimates: IEEE float32 with scaled int16), a 64-byte CAN FD frame of
20 signals and a multiplexed frame (``benchmarks/codec_classes.dbc``). Each
message is decoded (against cantools' ``decode(decode_choices=False)``) and
encoded (against ``encode`` strict, its default, range-checked as canplug
clamps, and ``strict=False``), through ``MessageCodec.decode`` / ``encode``.
Each timing is the best of several rounds, the rounds interleaving every
case so that a busy machine slows all of them alike. Prints a table and, as
the last line, a JSON summary (each row's ratio and the issue's target).

    python benchmarks/codec.py [--iterations N] [--rounds R]
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from canplug import compile_message, load_dbc, load_plugins
from _provenance import provenance  # benchmarks/_provenance.py

CLASSES_DBC = Path(__file__).resolve().parent / "codec_classes.dbc"


@dataclass
class Case:
    """One message of a class, with a frame and the values it holds."""

    key: str
    label: str
    float32: bool
    message: Any  # the cantools message
    codec: Any  # canplug's MessageCodec
    values: dict[str, float]
    payload: bytes


def _cases() -> list[Case]:
    types = load_plugins(strict=True).device_types
    mit = load_dbc(types["cubemars_ak80_9"].spec.dbc)
    odrive = load_dbc(types["odrive_position"].spec.dbc)
    classes = load_dbc(CLASSES_DBC)
    specs: list[tuple[str, str, bool, Any, str, dict[str, float]]] = [
        ("mit_command", "8-byte integer: MIT command", False, mit, "MIT_Command",
         {"p_des": 1.25, "v_des": -3.5, "kp": 20.0, "kd": 1.0, "t_ff": 0.5}),
        ("mit_reply", "8-byte integer: MIT reply", False, mit, "MIT_Reply",
         {"driver_id": 1, "position": 0.5, "velocity": -1.25, "torque": 2.0, "temperature": 35,
          "error_code": 0}),
        ("odrive_setpoint", "8-byte float32: ODrive setpoint", True, odrive, "Set_Input_Pos",
         {"Input_Pos": -0.75, "Vel_FF": 0.125, "Torque_FF": -0.5}),
        ("odrive_encoder", "8-byte float32: ODrive encoder", True, odrive, "Get_Encoder_Estimates",
         {"Pos_Estimate": 0.75, "Vel_Estimate": -1.5}),
        ("fd64", "64-byte CAN FD, 20 signals", False, classes, "FD_Status",
         {"position": 1.5, "velocity": -2.25, "torque": 3.5, "bus_voltage": 48.2, "bus_current": -3.1,
          "temp_motor": 45, "temp_driver": 40, "error_code": 0, "state": 8, "mode": 3, "iq": 2.5,
          "id": -0.25, "vq": 1.234, "vd": -0.5, "encoder_raw": 123456, "counter": 17,
          "timestamp_us": 987654321, "limit_flags": 5, "accel": -12.345, "crc": 0xBEEF}),
        ("mux", "multiplexed (page 1 of 4)", False, classes, "Mux_Telemetry",
         {"page": 1, "seq": 9, "temp_a": 40, "temp_b": 41, "temp_c": 39, "fan": 2400, "duty": 55.5}),
    ]
    out = []
    for key, label, float32, db, name, values in specs:
        message = db.get_message_by_name(name)
        codec = compile_message(db, name)
        payload = bytes(message.encode(values))
        assert codec.encode(values) == (payload, 0), name  # the same frame, or the timing means nothing
        decoded = message.decode(payload, decode_choices=False)
        assert codec.decode(payload) == decoded, name
        out.append(Case(key, label, float32, message, codec, values, payload))
    return out


def _target(case: Case, op: str) -> float:
    """Issue 13's targets: decode >= 3x; encode >= 5x strict, >= 2.5x non-strict."""
    return {"decode": 3.0, "encode_strict": 5.0, "encode_non_strict": 2.5}[op]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=5_000, help="calls per timing (default 5000)")
    parser.add_argument("--rounds", type=int, default=15, help="interleaved rounds; the best is kept")
    args = parser.parse_args()
    print(provenance())
    cases = _cases()
    timed: list[tuple[str, Callable[[], object]]] = []
    for case in cases:
        message, codec, values, payload = case.message, case.codec, case.values, case.payload
        timed += [
            (f"{case.key} decode cantools", lambda m=message, p=payload: m.decode(p, decode_choices=False)),
            (f"{case.key} decode canplug", lambda c=codec, p=payload: c.decode(p)),
            (f"{case.key} encode_strict cantools", lambda m=message, v=values: m.encode(v)),
            (f"{case.key} encode_non_strict cantools", lambda m=message, v=values: m.encode(v, strict=False)),
            (f"{case.key} encode canplug", lambda c=codec, v=values: c.encode(v)),
        ]
    best = {name: float("inf") for name, _ in timed}
    n = args.iterations
    for _ in range(args.rounds):
        for name, fn in timed:
            start = time.perf_counter_ns()
            for _ in range(n):
                fn()
            best[name] = min(best[name], (time.perf_counter_ns() - start) / n)
    print(f"{'message class':<34} {'operation':<18} {'cantools µs':>11} {'canplug µs':>10} "
          f"{'speed-up':>8} {'target':>7}")
    summary: dict[str, Any] = {}
    for case in cases:
        for op in ("decode", "encode_strict", "encode_non_strict"):
            base = best[f"{case.key} {op} cantools"]
            ours = best[f"{case.key} {'decode' if op == 'decode' else 'encode'} canplug"]
            target = _target(case, op)
            ratio = base / ours
            print(f"{case.label:<34} {op.replace('_', ' '):<18} {base / 1e3:>11.2f} {ours / 1e3:>10.2f} "
                  f"{ratio:>7.1f}x {target:>6.1f}x{'' if ratio >= target else '  (missed)'}")
            summary[f"{case.key}_{op}"] = {"cantools_us": base / 1e3, "canplug_us": ours / 1e3,
                                           "ratio": ratio, "target": target, "met": ratio >= target}
    print(json.dumps({"benchmark": "codec", "iterations": n, "rounds": args.rounds,
                      "all_met": all(row["met"] for row in summary.values()), **summary}))


if __name__ == "__main__":
    main()
