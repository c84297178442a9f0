"""How close ``canplug tune`` comes to the true limits of a set of firmware,
wire and converter parameters (issue 23, "Measure it").

For each preset (or the limits given on the command line) the script writes
a canplug configuration whose simulated devices have those limits
(``devices[].sim``, ``bus.sim``: docs/simulation.md), runs ``canplug tune
--fast --json`` (simulated time) and, unless ``--clock sim``, the real-clock
``canplug tune --json`` with the host made busy on purpose (one CPU-hog
process per core, started and stopped by this script), and sets the tune's
edges against the limits an independent event model computes for the same
parameters (``benchmarks/event_model.py``, which imports nothing of canplug):

- **delay edge**: the tune's smallest stable inter-frame delay at its
  starting rate, against the smallest delay at which no frame that matters
  is dropped (a FIFO or buffer overflow), every delay from it up to the
  tune's start delay holding;
- **rate edge**: the tune's highest stable rate at the delay it recommends,
  against the highest rate at which every reply reaches the host before the
  next cycle's commands (no late, no missed reply, no drop, no overrun),
  capped by what the tune is asked to respect: the bus-load ceiling
  (``--max-load``, 70 % of the nominal bits by default) and its maximum rate;
- **frame timeout**: the tune's recommended ``tx.frame_timeout_ms``, if it
  makes one, against the longest time a command spends from the host's send
  until it is complete on the wire, at the recommended rate and delay.

Targets (issue 23): within 5 % on the simulated clock; within 10 % on a busy
real clock, or the host named as the limit. Real-clock figures depend on
what else the machine runs: the load averages are printed beside them.

    python benchmarks/tune_accuracy.py                       # every preset, both clocks
    python benchmarks/tune_accuracy.py --preset converter --clock sim
    python benchmarks/tune_accuracy.py --name mine --devices 3 --parse-us 200 \\
        --latency-us 400 --fifo 2 --accept all --poll-us 1000 --buffer 4
    python benchmarks/tune_accuracy.py --clock real --real-starts default --window 1

The first line says which canplug was measured; the last line is a JSON
summary.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from _provenance import provenance  # benchmarks/_provenance.py
import event_model as em  # benchmarks/event_model.py

# ---- the limits under test --------------------------------------------------------

PRESETS: dict[str, dict[str, Any]] = {
    # a reply latency and parse time on a wire model: every reply comes after the
    # next cycle's commands over a wide range of rates, one per cycle (issue 23 item 1)
    "latency": {"devices": 4, "parse_us": [150], "latency_us": [2000], "fifo": [2],
                "accept": "own"},
    # the same with a shorter latency: the replies hold the wire when the next
    # cycle's commands are due, lateness grows cycle by cycle and misses show
    "latency_wire": {"devices": 4, "parse_us": [150], "latency_us": [1000], "fifo": [2],
                     "accept": "own"},
    # firmware that filters in software (every frame costs a parse) with a FIFO of 3
    "fifo3": {"devices": 5, "parse_us": [300], "latency_us": [200], "fifo": [3], "accept": "all"},
    # a USB-CAN converter with a 3-frame buffer and a 930 µs poll in front of arm4's firmware
    "converter": {"devices": 4, "parse_us": [150, 150, 180, 120], "latency_us": [200, 200, 250, 150],
                  "fifo": [2], "accept": "own", "poll_us": 930.0, "buffer": 3},
}

SIM_TARGET_PCT = 5.0
REAL_TARGET_PCT = 10.0
DELAY_FLOOR_US = 4.0
"""The tune's delay steps go straight to 0 below this: a true edge under it
and a tune edge of 0 agree."""


@dataclass
class Limits:
    """One set of firmware, wire and converter limits."""

    name: str
    devices: int
    parse_us: list[float]
    latency_us: list[float]
    fifo: list[int | None]
    accept: str = "own"
    bitrate: int = 1_000_000
    poll_us: float | None = None
    buffer: int = 16
    frames_per_poll: int | None = None
    host_queue: int = 64
    rx_buffer: int = 64

    def per_device(self, values: list[Any]) -> list[Any]:
        if len(values) == 1:
            return values * self.devices
        if len(values) != self.devices:
            raise ValueError(f"{self.name}: expected 1 or {self.devices} values, found {values}")
        return values

    def setup(self) -> em.BusSetup:
        devices = tuple(em.DeviceLimits(parse_us=p, reply_latency_us=l, fifo=f,
                                        accept_all=self.accept == "all")
                        for p, l, f in zip(self.per_device(self.parse_us),
                                           self.per_device(self.latency_us),
                                           self.per_device(self.fifo)))
        converter = None if self.poll_us is None else em.ConverterLimits(
            poll_us=self.poll_us, buffer=self.buffer, host_queue=self.host_queue,
            frames_per_poll=self.frames_per_poll, rx_buffer=self.rx_buffer)
        return em.BusSetup(devices, bitrate=self.bitrate, converter=converter)

    def describe(self) -> str:
        def one(values: list[Any]) -> str:
            return "/".join("-" if v is None else f"{v:g}" for v in values)

        text = (f"{self.devices} device(s), parse {one(self.parse_us)} µs, reply latency "
                f"{one(self.latency_us)} µs, RX FIFO {one(self.fifo)}, rx_accept {self.accept}, "
                f"{self.bitrate / 1e6:g} Mbit/s worst-case stuffing")
        if self.poll_us is not None:
            text += (f", converter: poll {self.poll_us:g} µs, buffer {self.buffer}"
                     + (f", {self.frames_per_poll} frames a poll" if self.frames_per_poll else ""))
        return text

    def config(self, channel: str) -> dict[str, Any]:
        """A canplug configuration of these limits (simulated MIT actuators)."""
        bus_sim: dict[str, Any] = {"wire": True, "frame_bits": "worst_case", "tx_queue": 10}
        if self.poll_us is not None:
            bus_sim["converter"] = {"poll_interval_us": self.poll_us, "buffer": self.buffer,
                                    "host_queue": self.host_queue, "rx_buffer": self.rx_buffer,
                                    "frames_per_poll": self.frames_per_poll}
        devices = []
        for index, (p, l, f) in enumerate(zip(self.per_device(self.parse_us),
                                              self.per_device(self.latency_us),
                                              self.per_device(self.fifo))):
            sim: dict[str, Any] = {"parse_time_us": p, "reply_latency_us": l, "rx_accept": self.accept,
                                   "tx_queue": 8}
            if f is not None:
                sim["rx_fifo"] = f
            devices.append({"name": f"m{index + 1}", "type": "cubemars_ak80_9", "node_id": index + 1,
                            "sim": sim})
        return {"bus": {"name": "bus", "interface": "virtual", "channel": channel,
                        "bitrate": self.bitrate, "sim": bus_sim},
                "loop": {"rate_hz": 1000}, "tx": {"inter_frame_delay_us": 0, "frame_timeout_ms": 1},
                "devices": devices, "simulate": True}


# ---- running the tune -------------------------------------------------------------

@dataclass
class TuneRun:
    """One ``canplug tune`` run and what it found."""

    clock: str
    start: str
    """How it started: ``default`` or ``--start-delay X``."""
    returncode: int
    wall_s: float
    result: dict[str, Any] | None
    stderr: str
    load_before: float
    load_after: float

    @property
    def refused(self) -> bool:
        return self.result is None

    @property
    def rec(self) -> dict[str, Any] | None:
        return None if self.result is None else self.result.get("recommendation")

    def steps(self, *phases: str) -> list[dict[str, Any]]:
        if self.result is None:
            return []
        return [s for s in self.result["steps"] if s["phase"] in phases and not s.get("retried")]

    @property
    def start_rate(self) -> float | None:
        return None if self.result is None else self.result["start"]["rate_hz"]

    @property
    def start_delay(self) -> float | None:
        return None if self.result is None else self.result["start"]["delay_us"]

    @property
    def max_rate(self) -> float | None:
        return None if self.result is None else self.result["start"]["max_rate_hz"]

    def delay_edge(self) -> float | None:
        """The smallest stable delay at the starting rate (the recommendation's,
        else the smallest stable verify/delay step's)."""
        rec = self.rec
        if rec is not None:
            return float(rec["delay_edge_us"])
        edges = (self.result or {}).get("device_edges")
        if edges:  # the host kept a recommendation from being made: the devices' own
            return float(edges["delay_edge_us"])
        stable = [s["delay_us"] for s in self.steps("verify", "delay") if s["stable"]]
        return min(stable) if stable else None

    def rate_delay(self) -> float | None:
        """The delay the rate phase ran at."""
        rec = self.rec
        if rec is not None:
            return float(rec["delay_us"])
        rate_steps = self.steps("rate")
        return rate_steps[0]["delay_us"] if rate_steps else None

    def rate_edge(self) -> float | None:
        rec = self.rec
        if rec is not None:
            return float(rec["rate_edge_hz"])
        edges = (self.result or {}).get("device_edges")
        if edges:
            return float(edges["rate_edge_hz"])
        stable = [s["rate_hz"] for s in self.steps("rate") if s["stable"]]
        return max(stable) if stable else None

    def limited_by(self) -> list[str]:
        rec = self.rec
        if rec is None:
            edges = (self.result or {}).get("device_edges") or {}
            return list(edges.get("rate_limited_by", []))
        return list(rec.get("rate_limited_by", []))

    def frame_timeout_us(self) -> float | None:
        """The frame timeout's edge the tune measured (issue 23 item 3): the
        longest time a command spent from its send until it was complete on
        the wire, before the margin (what the model's figure is), else the
        recommended timeout itself."""
        rec = self.rec
        if rec is None:
            return None
        for key, scale in (("frame_timeout_edge_us", 1.0), ("frame_timeout_us", 1.0),
                           ("frame_timeout_ms", 1e3)):
            if rec.get(key) is not None:
                return float(rec[key]) * scale
        return None

    def frame_timeout_ms(self) -> float | None:
        """The recommended tx.frame_timeout_ms (the edge, at least one cycle's
        frames on the wire, times the margin)."""
        rec = self.rec
        return None if rec is None or rec.get("frame_timeout_ms") is None else float(rec["frame_timeout_ms"])

    def host_limits_rate(self) -> bool:
        """Whether the tune says the host set its rate edge: the overrun
        criterion failed above it (the host's own period), or a limit names
        the host."""
        rec = self.rec
        return bool(rec and rec.get("host_limited")) or any(
            x == "overruns" or "host" in x.lower() for x in self.limited_by())

    def delay_host_limited(self) -> bool:
        """Whether the tune says the host set its delay edge: below it the
        devices held only where the host did not pace the frames at the
        asked delay (their gaps stretched)."""
        rec = self.rec
        edges = (self.result or {}).get("device_edges") or {}
        return bool((rec or {}).get("delay_host_limited") or edges.get("delay_host_limited"))

    def delay_host_gap_us(self) -> float | None:
        rec = self.rec
        edges = (self.result or {}).get("device_edges") or {}
        gap = (rec or {}).get("delay_host_gap_us") or edges.get("delay_host_gap_us")
        return None if gap is None else float(gap)

    def host_is_the_answer(self) -> bool:
        """Whether a tune without a recommendation says plainly that the host
        is why (today's stall note, "some misses may be the host's", is a
        hedge, not an answer: its clauses are left out)."""
        reason = (self.result or {}).get("reason") or ""
        plain = [part for part in reason.split(";") if "host stalled" not in part
                 and "may be the host's" not in part]
        return self.rec is None and any("host" in part.lower() for part in plain)

    def stall_note(self) -> bool:
        """Whether a note says some misses may be the host's (today's hedge:
        it does not say what limits)."""
        rec = self.rec
        texts = ([] if rec is None else rec.get("notes", [])) + [(self.result or {}).get("reason") or ""]
        return any("host stalled" in t for t in texts)

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {"clock": self.clock, "start": self.start,
                               "returncode": self.returncode, "wall_s": round(self.wall_s, 1),
                               "load_before": self.load_before, "load_after": self.load_after}
        if self.result is None:
            out["refused"] = self.stderr.strip().splitlines()[-1:] if self.stderr.strip() else []
            return out
        out.update(steps=len(self.result["steps"]), start_rate_hz=self.start_rate,
                   start_delay_us=self.start_delay, max_rate_hz=self.max_rate,
                   delay_edge_us=self.delay_edge(), rate_delay_us=self.rate_delay(),
                   rate_edge_hz=self.rate_edge(), limited_by=self.limited_by(),
                   frame_timeout_us=self.frame_timeout_us(),
                   frame_timeout_ms=self.frame_timeout_ms(),
                   host_limits_rate=self.host_limits_rate(),
                   host_is_the_answer=self.host_is_the_answer(), stall_note=self.stall_note(),
                   delay_host_limited=self.delay_host_limited(),
                   delay_host_gap_us=self.delay_host_gap_us(),
                   recommendation=None if self.rec is None else {
                       "rate_hz": self.rec["rate_hz"], "delay_us": self.rec["delay_us"],
                       "notes": self.rec.get("notes", [])},
                   reason=self.result.get("reason"))
        out["verify_steps"] = [{k: step.get(k) for k in (
            "rate_hz", "delay_us", "stable", "failures", "overrun_ratio", "period_max_us",
            "worst_missed_ratio", "attempt")} for step in self.result["steps"] if step["phase"] == "verify"]
        return out


    def record(self) -> dict[str, Any]:
        """Everything about the run, JSON-ready (``--keep``; ``--from`` reads it back)."""
        return {"clock": self.clock, "start": self.start, "returncode": self.returncode,
                "wall_s": self.wall_s, "stderr": self.stderr, "load_before": self.load_before,
                "load_after": self.load_after, "result": self.result}

    @classmethod
    def from_record(cls, data: dict[str, Any]) -> TuneRun:
        return cls(data["clock"], data["start"], data["returncode"], data["wall_s"], data["result"],
                   data["stderr"], data["load_before"], data["load_after"])


def run_tune(config: Path, *, fast: bool, start_delay: str | None, window: float,
             max_rate: float | None, timeout_s: float) -> TuneRun:
    cmd = [sys.executable, "-m", "canplug", "tune", str(config), "--json", "--window", f"{window:g}"]
    if fast:
        cmd.append("--fast")
    if start_delay is not None:
        cmd += ["--start-delay", start_delay]
    if max_rate is not None:
        cmd += ["--max-rate", f"{max_rate:g}"]
    load_before = os.getloadavg()[0]
    started = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    wall = time.perf_counter() - started
    result = None
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    if lines:
        result = json.loads(lines[-1])
    return TuneRun("sim" if fast else "real", "default" if start_delay is None
                   else f"--start-delay {start_delay}", proc.returncode, wall, result, proc.stderr,
                   load_before, os.getloadavg()[0])


@contextlib.contextmanager
def cpu_hogs(count: int) -> Iterator[list[int]]:
    """``count`` busy-looping processes, ended (by their pids) on the way out."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
             for _ in range(count)]
    try:
        yield [p.pid for p in procs]
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


# ---- the true limits and the comparison -------------------------------------------

@dataclass
class Truth:
    """The event model's limits for the points one tune run explored."""

    delay_us: float | None
    delay_fails_with: list[str]
    rate_physical_hz: float | None
    rate_fails_with: list[str]
    rate_at_bound: bool
    load_ceiling_hz: float
    rate_expected_hz: float | None
    rate_bound: str
    frame_timeout_us: float | None
    at_recommendation: dict[str, Any] = field(default_factory=dict)
    rate_startup_hz: float | None = None
    """The model's rate limit when the start-up (the enable frames, then the
    first cycle one delay behind) is run and cycles from the second on are
    judged: what a tune with a fixed warm-up of two cycles would judge (the
    tune before issue 23; the tune now leaves the start-up's backlog out,
    cycle by cycle, up to a fifth of its window)."""


def truth_for(limits: Limits, run: TuneRun, load_percent: float) -> Truth | None:
    if run.result is None or run.start_rate is None:
        return None
    setup = limits.setup()
    r0, d0 = float(run.start_rate), float(run.start_delay or 1000.0)
    top = float(run.max_rate or 2000.0)
    delay = em.min_delay_us(setup, r0, start_us=d0)
    rate_d = run.rate_delay()
    if rate_d is None:
        rate_d = delay.value if delay.value is not None else d0
    rate = em.max_rate_hz(setup, rate_d, start_hz=r0, top_hz=top * 1.1)
    ceiling = em.load_ceiling_hz(setup, load_percent)
    candidates = [(rate.value, "model: " + "; ".join(rate.fails_with) if rate.fails_with else "model"),
                  (ceiling, f"load ceiling {load_percent:g} %"), (top, "max rate")]
    valid = [(v, why) for v, why in candidates if v is not None]
    expected, bound = min(valid) if valid else (None, "-")
    if rate.value is None:
        expected, bound = None, "model: not stable at the start rate"
    truth = Truth(delay.value, delay.fails_with, rate.value, rate.fails_with, rate.at_bound,
                  ceiling, expected, bound, None)
    startup = em.max_rate_hz(setup, rate_d, start_hz=r0, top_hz=top * 1.1, startup=True, judge_from=1,
                             cycles=12 if setup.converter is not None else 40)
    truth.rate_startup_hz = startup.value
    rec = run.rec
    if rec is not None:
        rr, rd = float(rec["rate_hz"]), float(rec["delay_us"])
        verdict = em.judge_point(setup, rr, rd)
        truth.frame_timeout_us = verdict.residence_max_ns / 1e3
        worst = verdict.worst
        replies = worst.cycles * sum(1 for d in setup.devices if d.replies)
        truth.at_recommendation = {
            "rate_hz": rr, "delay_us": rd, "ok": verdict.ok, "why": verdict.why,
            "late": worst.late, "missed": worst.missed, "replies": replies,
            "late_devices": sorted(i + 1 for i in worst.late_by_device),
            "worst_lateness_us": worst.worst_lateness_ns / 1e3}
    return truth


def run_point(config: Path, rate_hz: float, delay_us: float, window: float) -> dict[str, Any]:
    """One point through the tune's own machinery, simulated time: the start
    and the maximum rate equal, the start and the smallest delay equal, so its
    verify step is the point (``canplug tune`` has no single-point mode)."""
    cmd = [sys.executable, "-m", "canplug", "tune", str(config), "--fast", "--json",
           "--window", f"{window:g}", "--start-rate", f"{rate_hz:g}", "--max-rate", f"{rate_hz:g}",
           "--start-delay", f"{delay_us:g}", "--min-delay", f"{delay_us:g}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    if not lines:
        return {"rate_hz": rate_hz, "delay_us": delay_us, "error": proc.stderr.strip()[-200:]}
    step = json.loads(lines[-1])["steps"][0]
    return {"rate_hz": rate_hz, "delay_us": delay_us, "missed": step["missed"],
            "commands": step["commands"], "fw_drops": step["sim_rx_dropped"],
            "stable": step["stable"], "failures": step["failures"]}


def phase_share(setup: em.BusSetup, rate_hz: float, delay_us: float, step_us: float = 1.0) -> float:
    """The share of cycle-start phases (every ``step_us`` over one poll) at
    which one cycle from an idle bus drops a frame that matters: how narrow a
    failure is (a low rate's cycles do not interact)."""
    conv = setup.converter
    assert conv is not None
    count = max(1, round(conv.poll_us / step_us))
    bad = 0
    for j in range(count):
        run = em.simulate(setup, rate_hz, delay_us, cycles=1, phase_ns=round(j * step_us * 1e3))
        bad += run.dropped > 0
    return bad / count


def converter_points(limits: Limits, config: Path, window: float) -> list[dict[str, Any]]:
    """The converter's delay edge, poll / buffer, and its neighbours (issue 23
    item 4), each through the simulator and the model."""
    setup = limits.setup()
    conv = setup.converter
    assert conv is not None
    edge = conv.poll_us / conv.buffer
    points = [(100.0, round(edge - 1.4, 1)), (100.0, edge - 1), (100.0, edge), (100.0, edge + 1),
              (103.0, round(edge - 1.4, 1))]
    out = []
    for rate, delay in points:
        row = run_point(config, rate, delay, window)
        verdict = em.judge_point(setup, rate, delay, criterion="drops", cycles=3)
        row["model_drops"] = not verdict.ok
        row["model_phase_share"] = phase_share(setup, rate, delay)
        out.append(row)
    return out


def _err(tune: float | None, true: float | None) -> float | None:
    if tune is None or true is None:
        return None
    if true == 0:
        return 0.0 if tune <= DELAY_FLOOR_US else None
    return 100.0 * (tune - true) / true


@dataclass
class Row:
    preset: str
    clock: str
    start: str
    what: str
    tune: str
    true: str
    error: float | None
    verdict: str
    note: str


def rows_for(preset: str, run: TuneRun, truth: Truth | None) -> list[Row]:
    target = SIM_TARGET_PCT if run.clock == "sim" else REAL_TARGET_PCT
    if run.result is None:
        why = (run.stderr.strip().splitlines() or ["no output"])[-1]
        return [Row(preset, run.clock, run.start, "-", "refused", "-", None, "no answer",
                    f"exit {run.returncode}: {why[:90]}")]
    assert truth is not None
    rows: list[Row] = []

    def verdict(error: float | None, host: str | None) -> str:
        if error is not None and abs(error) <= target:
            return "ok"
        if run.clock == "real" and host is not None:
            return host
        return "MISS" if error is not None else "n/a"

    answer = "host named" if run.host_is_the_answer() else None
    rate_host = answer or ("host: overruns" if run.host_limits_rate() else None)
    delay_host = answer or ("host: pacing" if run.delay_host_limited() else None)

    d_tune = run.delay_edge()
    d_err = _err(d_tune, truth.delay_us)
    d_note = "; ".join(truth.delay_fails_with)[:70]
    if d_tune is not None and truth.delay_us == 0 and d_err is None:
        d_note = f"true 0 µs, tune {d_tune:g} µs; " + d_note
    rows.append(Row(preset, run.clock, run.start, f"delay edge @ {run.start_rate:g} Hz",
                    "-" if d_tune is None else f"{d_tune:g} µs",
                    "-" if truth.delay_us is None else f"{truth.delay_us:.1f} µs",
                    d_err, verdict(d_err, delay_host) if d_tune is not None else (answer or "no answer"),
                    (d_note + ("" if run.delay_host_gap_us() is None else
                               f"; host paced {run.delay_host_gap_us():g} µs")
                     + ("; a note: some misses may be the host's" if run.stall_note() else ""))
                    if d_tune is not None else _reason(run)))
    r_tune = run.rate_edge()
    r_err = _err(r_tune, truth.rate_expected_hz)
    rate_d = run.rate_delay()
    note = truth.rate_bound
    if run.limited_by():
        note = f"tune: {', '.join(run.limited_by())}; true: {note}"
    rows.append(Row(preset, run.clock, run.start,
                    f"rate edge @ {'-' if rate_d is None else f'{rate_d:g}'} µs",
                    "-" if r_tune is None else f"{r_tune:g} Hz",
                    "-" if truth.rate_expected_hz is None else f"{truth.rate_expected_hz:.1f} Hz",
                    r_err, verdict(r_err, rate_host) if r_tune is not None else (answer or "no answer"),
                    note[:90] if r_tune is not None else _reason(run)))
    ft = run.frame_timeout_us()
    ft_err = _err(ft, truth.frame_timeout_us)
    rec = run.rec
    ft_ms = run.frame_timeout_ms()
    rows.append(Row(preset, run.clock, run.start,
                    "frame timeout" + ("" if rec is None else f" @ {rec['rate_hz']:g} Hz"),
                    "not tuned" if ft is None else f"{ft:g} µs",
                    "-" if truth.frame_timeout_us is None else f"{truth.frame_timeout_us:.1f} µs",
                    ft_err, "not tuned" if ft is None else verdict(ft_err, None),
                    "issue 23 item 3" if ft is None else
                    ("send to wire end, before the margin" + (f"; recommended {ft_ms:g} ms"
                                                              if ft_ms is not None else ""))))
    return rows


def _reason(run: TuneRun) -> str:
    reason = (run.result or {}).get("reason") or ""
    return reason[:110]


def _fmt_err(error: float | None) -> str:
    return "-" if error is None else f"{error:+.1f} %"


def print_rows(rows: list[Row]) -> None:
    head = (f"{'preset':<12} {'clock':<5} {'start':<18} {'edge':<24} {'tune':>11} {'true':>11} "
            f"{'error':>8}  {'verdict':<14} note")
    print(head)
    for r in rows:
        print(f"{r.preset:<12} {r.clock:<5} {r.start:<18} {r.what:<24} {r.tune:>11} {r.true:>11} "
              f"{_fmt_err(r.error):>8}  {r.verdict:<14} {r.note}")


def closed_forms(limits: Limits) -> list[tuple[str, float]]:
    """The first-principles figures that apply to these limits."""
    setup = limits.setup()
    out = [("bus ceiling (100 % worst case) Hz", em.bus_ceiling_hz(setup)),
           ("load ceiling (70 % nominal) Hz", em.load_ceiling_hz(setup))]
    if limits.accept == "all":
        out.append(("FIFO burst min delay µs (a lower bound: replies in the burst add to it)",
                    em.burst_min_delay_us(setup)))
    if setup.converter is not None:
        out.append(("converter min delay µs (poll / buffer)",
                    em.converter_min_delay_us(setup.converter, limits.devices)))
        if limits.devices == 1:
            out.append(("converter round-trip rate limit Hz", em.converter_latency_rate_limit_hz(setup)))
    elif limits.accept == "own":
        out.append(("reply latency rate limit Hz at 0 µs (an upper bound: no wire contention)",
                    em.latency_rate_limit_hz(setup, 0.0)))
    return out


# ---- the command line ---------------------------------------------------------------

def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",")]


def _fifos(text: str) -> list[int | None]:
    return [None if v in ("none", "-") else int(v) for v in text.split(",")]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", action="append", choices=sorted(PRESETS),
                        help="a preset to run (repeatable; default: all, unless limits are given)")
    custom = parser.add_argument_group("limits of your own (one value, or one per device)")
    custom.add_argument("--name", default="custom")
    custom.add_argument("--devices", type=int)
    custom.add_argument("--parse-us", type=_floats, default=[150.0])
    custom.add_argument("--latency-us", type=_floats, default=[200.0])
    custom.add_argument("--fifo", type=_fifos, default=[2])
    custom.add_argument("--accept", choices=("own", "all"), default="own")
    custom.add_argument("--bitrate", type=int, default=1_000_000)
    custom.add_argument("--poll-us", type=float, default=None, help="a converter's USB poll")
    custom.add_argument("--buffer", type=int, default=16, help="the converter's TX buffer")
    custom.add_argument("--frames-per-poll", type=int, default=None)
    parser.add_argument("--clock", choices=("sim", "real", "both"), default="both")
    parser.add_argument("--real-starts", default="default,0,1",
                        help="start delays of the real-clock tunes, comma-separated "
                             "('default': the tune's own; default: default,0,1)")
    parser.add_argument("--window", type=float, default=1.0, help="each step's window (s)")
    parser.add_argument("--repeat", type=int, default=1,
                        help="real-clock tunes per preset and start (they vary run to run)")
    parser.add_argument("--max-rate", type=float, default=None, help="passed to canplug tune")
    parser.add_argument("--max-load", type=float, default=70.0,
                        help="the load ceiling the tune respects (its default, 70)")
    parser.add_argument("--hogs", type=int, default=os.cpu_count() or 1,
                        help="CPU-hog processes during the real-clock tunes (default one per core)")
    parser.add_argument("--keep", type=Path, default=None,
                        help="keep the configurations and tune runs in this directory")
    parser.add_argument("--from", dest="from_dir", type=Path, default=None,
                        help="judge the runs kept in this directory (--keep) instead of running "
                             "tunes (the single points run again, simulated)")
    parser.add_argument("--timeout", type=float, default=900.0, help="most seconds one tune may take")
    parser.add_argument("--no-points", action="store_true",
                        help="skip the converter's single points around poll / buffer (issue 23 item 4)")
    args = parser.parse_args(argv)
    if args.devices is not None and args.preset:
        parser.error("give --preset or limits of your own (--devices ...), not both")
    return args


def chosen(args: argparse.Namespace) -> list[Limits]:
    if args.devices is not None:
        return [Limits(args.name, args.devices, args.parse_us, args.latency_us, args.fifo,
                       args.accept, args.bitrate, args.poll_us, args.buffer, args.frames_per_poll)]
    names = args.preset or list(PRESETS)
    return [Limits(name, **PRESETS[name]) for name in names]


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    # a SIGTERM ends the run through the finally blocks (the hogs are stopped)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    print(provenance())
    print(f"canplug tune against an independent event model (benchmarks/event_model.py); targets: "
          f"within {SIM_TARGET_PCT:g} % on the simulated clock, {REAL_TARGET_PCT:g} % on a busy "
          f"real clock or the host named; window {args.window:g} s")
    every = chosen(args)
    with contextlib.ExitStack() as stack:
        workdir = args.keep if args.keep is not None else Path(
            stack.enter_context(tempfile.TemporaryDirectory(prefix="tuneacc-")))
        workdir.mkdir(parents=True, exist_ok=True)
        configs: dict[str, Path] = {}
        for limits in every:
            path = workdir / f"{limits.name}.yaml"
            channel = f"tuneacc-{limits.name}-{os.getpid()}"
            path.write_text(yaml.safe_dump(limits.config(channel), sort_keys=False), encoding="utf-8")
            configs[limits.name] = path
        runs: dict[str, list[TuneRun]] = {limits.name: [] for limits in every}
        if args.from_dir is not None:
            for limits in every:
                kept = sorted(args.from_dir.glob(f"{limits.name}-*-*.json"),
                              key=lambda path: int(path.stem.split("-")[-2]))
                runs[limits.name] = [TuneRun.from_record(json.loads(path.read_text(encoding="utf-8")))
                                     for path in kept]
        if args.clock in ("sim", "both") and args.from_dir is None:
            for limits in every:
                runs[limits.name].append(run_tune(configs[limits.name], fast=True, start_delay=None,
                                                  window=args.window, max_rate=args.max_rate,
                                                  timeout_s=args.timeout))
        points: dict[str, list[dict[str, Any]]] = {}
        if args.clock in ("sim", "both") and not args.no_points:
            for limits in every:
                if limits.poll_us is not None:
                    points[limits.name] = converter_points(limits, configs[limits.name], args.window)
        hog_note = ""
        if args.clock in ("real", "both") and args.from_dir is None:
            starts = [None if s == "default" else s for s in args.real_starts.split(",") if s]
            load0 = os.getloadavg()[0]
            with cpu_hogs(args.hogs) as pids:
                time.sleep(1.0)
                for _ in range(args.repeat):
                    for limits in every:
                        for start in starts:
                            runs[limits.name].append(run_tune(
                                configs[limits.name], fast=False, start_delay=start,
                                window=args.window, max_rate=args.max_rate, timeout_s=args.timeout))
            hog_note = (f"real clock: {args.hogs} CPU hog(s) (pids {', '.join(map(str, pids))}) on "
                        f"{os.cpu_count()} CPUs, load average {load0:.2f} before them")
        if args.from_dir is not None and (args.from_dir / "_real_clock.txt").is_file():
            hog_note = (args.from_dir / "_real_clock.txt").read_text(encoding="utf-8").strip()
        if args.keep is not None:
            if hog_note:
                (workdir / "_real_clock.txt").write_text(hog_note + "\n", encoding="utf-8")
            for name, rs in runs.items():
                for index, r in enumerate(rs):
                    (workdir / f"{name}-{index}-{r.clock}.json").write_text(
                        json.dumps(r.record(), indent=1), encoding="utf-8")

    all_rows: list[Row] = []
    summary: dict[str, Any] = {"benchmark": "tune_accuracy", "window_s": args.window,
                               "targets_pct": {"sim": SIM_TARGET_PCT, "real": REAL_TARGET_PCT},
                               "presets": {}}
    for limits in every:
        print()
        print(f"== {limits.name}: {limits.describe()}")
        forms = closed_forms(limits)
        print("   closed forms: " + ", ".join(f"{k} {v:.1f}" for k, v in forms))
        entry: dict[str, Any] = {"limits": limits.describe(), "closed_forms": dict(forms), "runs": []}
        for run in runs[limits.name]:
            truth = truth_for(limits, run, args.max_load)
            rows = rows_for(limits.name, run, truth)
            all_rows += rows
            run_out = run.summary()
            if truth is not None:
                run_out["true"] = {"delay_us": truth.delay_us, "delay_fails_with": truth.delay_fails_with,
                                   "rate_physical_hz": truth.rate_physical_hz,
                                   "rate_fails_with": truth.rate_fails_with,
                                   "load_ceiling_hz": truth.load_ceiling_hz,
                                   "rate_expected_hz": truth.rate_expected_hz,
                                   "rate_bound": truth.rate_bound,
                                   "frame_timeout_us": truth.frame_timeout_us,
                                   "rate_startup_hz": truth.rate_startup_hz,
                                   "at_recommendation": truth.at_recommendation}
                at = truth.at_recommendation
                phys = ("-" if truth.rate_physical_hz is None else f"{truth.rate_physical_hz:.1f} Hz"
                        + (" (no failure up to the search's end)" if truth.rate_at_bound else ""))
                line = (f"   {run.clock:<4} {run.start:<18} {len(run.result['steps'])} steps, "
                        f"{run.wall_s:.1f} s; model at the tune's points: delay {truth.delay_us:.2f} µs, "
                        f"physical rate {phys}, load ceiling {truth.load_ceiling_hz:.1f} Hz"
                        if run.result is not None and truth.delay_us is not None else
                        f"   {run.clock:<4} {run.start:<18} exit {run.returncode}, {run.wall_s:.1f} s")
                print(line)
                for first in run.summary().get("verify_steps", []) if run.clock == "real" else []:
                    print(f"        verify ({first['rate_hz']:g} Hz, {first['delay_us']:g} µs, attempt "
                          f"{first['attempt']}): overruns {100 * (first['overrun_ratio'] or 0):.1f} %, "
                          f"worst device missed {100 * (first['worst_missed_ratio'] or 0):.1f} %, longest "
                          f"period {(first['period_max_us'] or 0) / 1e3:.1f} ms; load average "
                          f"{run.load_before:.2f} -> {run.load_after:.2f}")
                if truth.rate_startup_hz is not None:
                    print(f"        model rate limit with the start-up judged from the second cycle "
                          f"(a fixed 2-cycle warm-up): {truth.rate_startup_hz:.1f} Hz")
                if at:
                    print(f"        at the recommendation ({at['rate_hz']:g} Hz, {at['delay_us']:g} µs) "
                          f"the model has {at['late']} late and {at['missed']} missed of "
                          f"{at['replies']} replies"
                          + (f" (devices {', '.join(map(str, at['late_devices']))}, up to "
                             f"{at['worst_lateness_us']:.0f} µs late)" if at["late_devices"] else ""))
                if run.result is not None and run.result.get("reason"):
                    print(f"        no recommendation: {run.result['reason'][:300]}")
                if run.rec is not None:
                    for note in run.rec.get("notes", []):
                        print(f"        note: {note[:300]}")
            else:
                print(f"   {run.clock:<4} {run.start:<18} exit {run.returncode}: "
                      + " ".join(run.stderr.strip().splitlines()[-1:])[:200])
            run_out["rows"] = [r.__dict__ for r in rows]
            entry["runs"].append(run_out)
        if limits.name in points:
            print("   single points (simulated time, the tune's verify step) against the model:")
            for row in points[limits.name]:
                if "error" in row:
                    print(f"     {row['rate_hz']:g} Hz, {row['delay_us']:g} µs: {row['error']}")
                    continue
                print(f"     {row['rate_hz']:g} Hz, {row['delay_us']:g} µs: simulator {row['missed']} missed "
                      f"of {row['commands']} ({row['fw_drops']} fw drops); model "
                      + (f"drops at {100 * row['model_phase_share']:.2f} % of the phases"
                         if row["model_drops"] else "no drop at any phase"))
            entry["points"] = points[limits.name]
        summary["presets"][limits.name] = entry
    print()
    if hog_note:
        print(hog_note)
        summary["real_clock"] = hog_note
    print_rows(all_rows)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
