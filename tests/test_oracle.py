"""The differential suite (issue 18, item 2): every value the engine reports,
every cycle, against an independent decoder.

Configurations are drawn at random (hypothesis) from every bundled device
type and the tutorial's, mixing models, node ids, addressing schemes, buses,
signal ranges, fault schedules and short or dropped replies; each runs on
canplug's simulator under a fake clock with random command targets, and
after every ``read()`` every state interface (``get_state`` and the
snapshot), every stream's age (and, without coalescing, its count), the
device counters and every fault signal are compared with the oracle
(``tests/oracle/model.py``: cantools on each device's own DBC and ranges,
routing by the type's declared addressing, the plugin's ``convert_feedback``)
at float rounding (rel 1e-9, abs 1e-12). A recorded run is also decoded by
canplug's offline path and replayed, against the oracle and the live run at
the same instants. See ``docs/reliability.md, "Every value against an oracle"``.

Runs derandomized by default (the same examples every run, as CI needs);
``CANPLUG_ORACLE_RANDOM=1`` draws new ones, ``CANPLUG_ORACLE_EXAMPLES=N``
sets how many.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from canplug import CanSystem, FakeClock, load_config_text
from canplug.device import Device

from oracle import catalog
from oracle.harness import DeviceDraw, Refused, Run, Scenario, run_scenario, same
from oracle.model import Frame, Oracle, load_ranged_db
from oracle.recorded import check_decode, check_replay
from oracle.strategies import TYPE_NAMES, rangeable_signals, scenarios, schemes_of

EXAMPLES = int(os.environ.get("CANPLUG_ORACLE_EXAMPLES", "200"))
RECORDED_EXAMPLES = max(1, EXAMPLES // 6)
RANDOM = os.environ.get("CANPLUG_ORACLE_RANDOM") == "1"


def _settings(examples: int) -> Callable[..., object]:
    return settings(max_examples=examples, deadline=None, derandomize=not RANDOM, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                           HealthCheck.data_too_large])


def _report(run: Run, extra: Sequence[str] = ()) -> str:
    lines = [*run.mismatches[:12], *extra[:12]]
    more = len(run.mismatches) + len(extra) - len(lines)
    return ("the engine disagrees with the oracle:\n  " + "\n  ".join(lines)
            + (f"\n  ... and {more} more" if more > 0 else "")
            + f"\nconfiguration ({run.scenario.rate_hz:g} Hz, {run.scenario.cycles} cycles, "
              f"seed {run.scenario.seed}, act {run.scenario.act}):\n{run.config_text}")


def _run(scenario: Scenario, **kwargs: object) -> Run:
    """``run_scenario``, a configuration canplug refuses assumed away."""
    try:
        return run_scenario(scenario, **kwargs)  # type: ignore[arg-type]
    except Refused:
        assume(False)
        raise AssertionError("unreachable")  # pragma: no cover


# ---- the property ---------------------------------------------------------------------------

AK = "cubemars_ak"
MIXED = Scenario(
    devices=(DeviceDraw("cubemars_ak10_9", 2), DeviceDraw("cubemars_ak80_9", 1),
             DeviceDraw("cubemars_ak70_10", 3, faults=((0.004, 2), (0.012, 0))),
             DeviceDraw("cubemars_ak60_6", 4, bus=1, short_reply=True),
             DeviceDraw("cubemars_ak80_9", 7, bus=1, ranges=(("MIT_Reply.torque", -6.0, 6.0),)),
             DeviceDraw("odrive_position", 3, bus=1, faults=((0.01, 0x20),)),
             DeviceDraw("odrive_velocity", 1, bus=2), DeviceDraw("odrive_torque", 2, bus=2),
             DeviceDraw("canplug_imu", 0, bus=2), DeviceDraw("canplug_power_board", 1, bus=0),
             DeviceDraw("acme_servo", 5, bus=0), DeviceDraw("acme_servo_geared", 6, bus=2)),
    buses=3, rate_hz=200.0, cycles=12, coalesce=False, seed=7, act=(5, 5, "set_zero"))
"""Every type, mixed CubeMars models sharing the reply id on two buses, a
config range, faults, short replies, coalescing off: tried first, every run."""


def _assert_coverage(seen: Sequence[Scenario]) -> None:
    """The examples that ran reached what the suite is for."""
    types = {d.type for s in seen for d in s.devices}
    assert types == set(TYPE_NAMES), f"types never drawn: {set(TYPE_NAMES) - types}"
    schemes = set().union(*(schemes_of(catalog.device_types()[t]) for t in types))
    assert {"offset", "shift", "payload", "field"} <= schemes, schemes
    mixed = [s for s in seen if any(len({d.type for d in s.devices if d.bus == b and
                                         d.type.startswith(AK)}) >= 2 for b in range(s.buses))]
    assert len(mixed) >= 3, "mixed CubeMars models on one reply id: too few examples"
    assert sum(len({(d.type, d.node_id) for d in s.devices}) >= 3 for s in seen) >= 5
    assert len({d.node_id for s in seen for d in s.devices}) >= 10, "too few node ids"
    assert sum(len({d.bus for d in s.devices}) >= 2 for s in seen) >= 3, "multiple buses"
    assert {s.coalesce for s in seen} == {True, False}
    assert any(d.faults for s in seen for d in s.devices)
    assert any(d.ranges for s in seen for d in s.devices)
    assert len({s.rate_hz for s in seen}) >= 4


def test_every_value_of_every_cycle_matches_the_oracle() -> None:
    seen: list[Scenario] = []

    @_settings(EXAMPLES)
    @given(scenarios())
    @example(MIXED)
    def check(scenario: Scenario) -> None:
        run = _run(scenario)
        seen.append(scenario)
        assert not run.mismatches, _report(run)

    check()
    _assert_coverage(seen)


def test_a_recording_decodes_and_replays_to_the_oracle_at_the_live_instants() -> None:
    @_settings(RECORDED_EXAMPLES)
    @given(scenarios(max_devices=4), st.sampled_from([".log", ".blf", ".asc", ".csv"]))
    @example(MIXED, ".blf")
    def check(scenario: Scenario, suffix: str) -> None:
        if suffix == ".csv" and scenario.buses > 1:
            suffix = ".log"  # a .csv keeps no bus: one bus only
        types = catalog.device_types()
        with tempfile.TemporaryDirectory(prefix="canplug-oracle-") as tmp:
            log = Path(tmp) / f"run{suffix}"
            run = _run(scenario, record=log, stop_at_first=False)
            config = Path(tmp) / "config.yaml"
            config.write_text(run.config_text, encoding="utf-8")
            decoded, compared = check_decode(run, log, types)
            replayed, matched = check_replay(run, log, config, types)
        problems = [*(f"decode: {p}" for p in decoded), *(f"replay: {p}" for p in replayed)]
        assert not run.mismatches and not problems, _report(run, problems)
        assert compared == run.owned, (compared, run.owned)  # every frame a device sent, in the log
        assert matched >= 1, "no replay step after a live read"

    check()


# ---- the defect of issue 18, deterministic -------------------------------------------------------

def _one_bus(devices: str) -> str:
    return ("bus: {interface: virtual, channel: CHANNEL, bitrate: 1000000}\n"
            f"devices:\n{devices}simulate: true\n")


@pytest.fixture
def crafted(channel: str) -> Iterator[Callable[[str], tuple[CanSystem, can.BusABC]]]:
    """A system of the given devices on ``channel``, configured, and a peer
    bus to send it frames (no simulator: the frames are the test's)."""
    opened: list[tuple[CanSystem, can.BusABC]] = []

    def make(devices: str) -> tuple[CanSystem, can.BusABC]:
        spec = load_config_text(_one_bus(devices).replace("CHANNEL", channel))
        system = CanSystem(spec, catalog.device_types(), clock=FakeClock(), watchdog_thread=False)
        peer = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        system.configure()
        opened.append((system, peer))
        return system, peer

    yield make
    for system, peer in opened:
        system.shutdown()
        peer.shutdown()


def _reply(node: int, torque_raw: int, error: int = 0) -> bytes:
    """An MIT reply: position 0, velocity 0, ``torque_raw``, 25 °C, ``error``."""
    return bytes([node, 0x80, 0x00, 0x80, 0x08 | (torque_raw >> 8), torque_raw & 0xFF, 0x41, error])


def _oracle_value(devices: str, device: str, data: bytes, local: str) -> float:
    """What the oracle makes of ``data`` for ``device``'s interface ``local``."""
    spec = load_config_text(_one_bus(devices).replace("CHANNEL", "unused"))
    oracle = Oracle(spec, catalog.device_types())
    frame = Frame(1.0, 0, False, False, data)
    owners = oracle.route(spec.bus_specs[0].name, frame)
    assert [d.name for d, _ in owners] == [device]
    owner, message = owners[0]
    owner.take(message, frame, 0)
    return owner.state[local]


@pytest.mark.parametrize(("devices", "node", "joint", "expected"), [
    # issue 18's minimal case: the AK80-9 reports 0.142857 (AK10-9's ±65 N·m) for 0.0395604
    ("  - {name: a, type: cubemars_ak10_9, node_id: 2, joint: ja}\n"
     "  - {name: b, type: cubemars_ak80_9, node_id: 1, joint: jb}\n", 1, "jb", 0.0395604),
    # the other way round: the AK10-9 decoded with the AK80-9's ±18 N·m
    ("  - {name: b, type: cubemars_ak80_9, node_id: 1, joint: jb}\n"
     "  - {name: a, type: cubemars_ak10_9, node_id: 2, joint: ja}\n", 2, "ja", 0.1428571),
    # one model, its own range from the configuration: a codec of its own too
    ("  - {name: a, type: cubemars_ak80_9, node_id: 2, joint: ja}\n"
     "  - {name: b, type: cubemars_ak80_9, node_id: 1, joint: jb,\n"
     "     signal_ranges: {MIT_Reply.torque: {minimum: -6, maximum: 6}}}\n", 1, "jb", 0.0131868),
])
def test_a_reply_shared_by_devices_decodes_with_that_devices_own_ranges(
        crafted: Callable[[str], tuple[CanSystem, can.BusABC]], devices: str, node: int, joint: str,
        expected: float) -> None:
    system, peer = crafted(devices)
    data = _reply(node, 2052)  # torque raw 2052 of 4095
    peer.send(can.Message(arbitration_id=0, data=data, is_extended_id=False))
    system.read()
    oracle = _oracle_value(devices, "b" if joint == "jb" else "a", data, "effort")
    assert math.isclose(oracle, expected, rel_tol=1e-6)
    assert same(system.get_state(f"{joint}/effort"), oracle), (system.get_state(f"{joint}/effort"), oracle)
    assert same(system.snapshot()["joints"][joint]["effort"], oracle)  # type: ignore[typeddict-item]


def test_the_minimal_case_of_issue_18_runs_clean_on_the_simulator() -> None:
    run = run_scenario(Scenario((DeviceDraw("cubemars_ak10_9", 2), DeviceDraw("cubemars_ak80_9", 1)),
                                cycles=20))
    assert not run.mismatches, _report(run)
    assert run.accepted >= 38  # every cycle's replies taken (activation replies too)


# ---- issues the suite found, fixed ------------------------------------------------------------

def test_coalescing_keeps_the_frames_that_confirm_a_fault(
        crafted: Callable[[str], tuple[CanSystem, can.BusABC]]) -> None:
    # two replies saying over-voltage (3) in one drain: confirm 2 is met by what the device sent
    system, peer = crafted("  - {name: m, type: cubemars_ak80_9, node_id: 1, joint: j}\n")
    for _ in range(2):
        peer.send(can.Message(arbitration_id=0, data=_reply(1, 2047, error=3), is_extended_id=False))
    system.read()
    assert system.snapshot()["devices"]["m"]["fault_signals"]["error"]["value"] == 3


# ---- the oracle itself ------------------------------------------------------------------------

def _lsb_cases() -> Iterator[tuple[str, str]]:
    for name in TYPE_NAMES:
        spec = catalog.device_types()[name].spec
        for stream in spec.feedback.values():
            yield name, stream.message


@pytest.mark.parametrize(("type_name", "message"), sorted(set(_lsb_cases())))
def test_the_tolerance_tells_one_lsb_of_every_feedback_signal(type_name: str, message: str) -> None:
    spec = catalog.device_types()[type_name].spec
    db = load_ranged_db(str(spec.dbc), tuple(sorted((k, r.minimum, r.maximum)
                                                    for k, r in spec.signal_ranges.items())))
    for signal in db.get_message_by_name(message).signals:
        if signal.is_float:  # one float32 step at the largest magnitude a device reports here
            value = 1e4
            step = math.ulp(1e4) * 2**29  # float32 has 29 fewer mantissa bits than float64
        else:  # one raw step at the far end of the range, where it is relatively smallest
            step = abs(signal.conversion.scale)
            top = (1 << (signal.length - (1 if signal.is_signed else 0))) - 1
            value = signal.conversion.offset + signal.conversion.scale * top
        assert not same(value - step, value), (message, signal.name, value, step)


def test_a_planted_one_lsb_error_in_the_engine_is_caught(monkeypatch: pytest.MonkeyPatch) -> None:
    handler = Device._handler

    def planted(self: Device, route: object, streams: object) -> Callable[..., bool]:
        inner = handler(self, route, streams)  # type: ignore[arg-type]

        def handle(msg: can.Message, now_ns: int, skipped: int = 0, /) -> bool:
            known = inner(msg, now_ns, skipped)
            if self.device_type.name == "cubemars_ak80_9" and self.state["effort"] == self.state["effort"]:
                self.state["effort"] += 36 / 4095  # one LSB of the AK80-9's torque
            return known
        return handle

    monkeypatch.setattr(Device, "_handler", planted)
    run = run_scenario(Scenario((DeviceDraw("cubemars_ak80_9", 1),), cycles=5))
    assert run.mismatches and all("effort" in m for m in run.mismatches), run.mismatches


def test_every_rangeable_signal_is_an_unsigned_integer() -> None:
    for name in TYPE_NAMES:
        db = load_ranged_db(str(catalog.device_types()[name].spec.dbc), ())
        for key in rangeable_signals(name):
            message, _, signal = key.partition(".")
            sig = db.get_message_by_name(message).get_signal_by_name(signal)
            assert not sig.is_float and not sig.is_signed, key
