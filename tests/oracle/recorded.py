"""A recorded run against the oracle and the live values.

- **decode**: every frame of the log that a device sent, through canplug's
  offline decode path (``canplug.decoding``: ``read_log`` and ``WireMap``,
  what ``canplug decode`` and ``replay`` use), against the oracle's routing
  and cantools decode of the same bytes with that device's own ranges;
- **replay**: the log through :class:`canplug.replay.Replay`, and at every
  step that falls on a live ``read()`` (the same instant), every state
  interface against the oracle's value and the live engine's.
"""

from __future__ import annotations

import bisect
from collections.abc import Mapping
from pathlib import Path

import can

from canplug import CanSystem, DeviceType
from canplug.tools.wire_map import WireMap, read_log
from canplug.tools.replay import Replay

from oracle.harness import Run, same
from oracle.model import Frame, Oracle

__all__ = ["check_decode", "check_replay"]

_START_NS = 1_000_000_000  # the replay's clock at the log's first frame (canplug.replay)


def check_decode(run: Run, log: Path, device_types: Mapping[str, DeviceType]) -> tuple[list[str], int]:
    """Mismatches between canplug's decode of the log's received frames and
    the oracle's, and how many frames were compared."""
    problems: list[str] = []
    system = CanSystem(run.spec, device_types)  # unconfigured: its devices, for the wire map
    wire = WireMap(system.devices)
    oracle = Oracle(run.spec, device_types)
    compared = 0
    for number, frame in enumerate(read_log(log, run.spec.bus_specs, wire), 1):
        msg = frame.msg
        raw = Frame(float(msg.timestamp), msg.arbitration_id, bool(msg.is_extended_id),
                    bool(msg.is_remote_frame), bytes(msg.data))
        if frame.sent:
            problems.extend(_check_sent(wire, oracle, number, frame.bus, msg, raw))
            continue
        decoded = wire.decode(frame.bus, msg, False)
        owners = oracle.route(frame.bus, raw)
        where = f"log frame {number} (bus {frame.bus}, 0x{raw.arbitration_id:X} {raw.data.hex()})"
        if not owners:
            if decoded.status != "unknown":
                problems.append(f"{where}: decode says {decoded.status} {decoded.device}, "
                                f"the oracle knows no device of it")
            continue
        device, message = owners[0]
        judged = device.judge(message, raw.data, raw.arbitration_id)
        compared += 1
        if (decoded.device, decoded.message) != (device.name, message):
            problems.append(f"{where}: decode says device {decoded.device} message "
                            f"{decoded.message}, the oracle {device.name} {message}")
            continue
        status = "ok" if judged.accepted or judged.count == "feedback_errors" else "malformed"
        if decoded.status != status:
            problems.append(f"{where}: decode says {decoded.status} ({decoded.reason}), the oracle "
                            f"{status} ({judged.reason})")
            continue
        for name, value in judged.signals.items():
            got = decoded.signals.get(name)
            if not same(got, value):
                problems.append(f"{where}: {device.name} [{device.type_spec.name}] {message}.{name}: "
                                f"decode {got!r}, oracle {value!r}")
        extra = sorted(set(decoded.signals) - set(judged.signals))
        if extra:
            problems.append(f"{where}: decode gives signals the frame does not hold: {extra}")
    return problems, compared


def _check_sent(wire: WireMap, oracle: Oracle, number: int, bus: str, msg: can.Message,
                raw: Frame) -> list[str]:
    """A frame the host sent, labelled by canplug's decode as the oracle labels it."""
    decoded = wire.decode(bus, msg, True)
    roles = oracle.sent(bus, raw)
    if not roles:
        return []  # not a frame the oracle can place (it does not model every host frame)
    got = (decoded.device, None if decoded.role is None else decoded.role.kind,
           None if decoded.role is None else decoded.role.name)
    wanted = [(device.name, kind, name) for device, kind, name in roles]
    if got in wanted:
        return []
    return [f"log frame {number} (bus {bus}, sent, 0x{raw.arbitration_id:X} "
            f"{'remote' if raw.remote else raw.data.hex()}): decode labels it "
            f"{got[1]} {got[2]} of {got[0]}, the oracle {' or '.join(f'{k} {n} of {d}' for d, k, n in wanted)}"]


def check_replay(run: Run, log: Path, config: Path,
                 device_types: Mapping[str, DeviceType]) -> tuple[list[str], int]:
    """Mismatches between the replay's state at each step and the live run's
    (the oracle's and the engine's) at that instant, and its missed replies
    and the live engine's, and how many steps were compared.

    A received frame is in the log at the time the live ``read()`` drained
    it, so a replay step at ``t`` has taken exactly the frames of the live
    reads up to ``t``: its state is the state after the last of them."""
    problems: list[str] = []
    times = [t for t, _, _ in run.trace]
    compared = 0
    # A replay cannot tell the actions a cycle sends (policy disable's, re-enabling, a
    # fault's), which owe replies, from those that owe none (canplug.replay's docstring):
    # their devices' missed replies are not compared.
    unaccountable = {d.name for d in run.spec.devices
                     if d.policy.on_stale == "disable" or (
                         d.policy.on_stale is None
                         and device_types[d.type].spec.policy.on_stale == "disable")
                     or device_types[d.type].spec.on_fault}
    with Replay(log, config, device_types) as replay:
        # a log's times may be relative to its start (.asc, .blf): the replay's 0 is
        # the first frame, whose live time the run noted
        assert run.first_frame_ns is not None
        for step in replay.steps():
            at = run.first_frame_ns + (step.t_ns - _START_NS)
            index = bisect.bisect_right(times, at) - 1
            if index < 0:
                continue
            compared += 1
            live_ns, engine, expected = run.trace[index]
            for name, value in expected.items():
                got = replay.system.get_state(name)
                if not same(got, value):
                    problems.append(f"replay step at {step.t_s * 1e3:g} ms (live read at "
                                    f"{(live_ns - run.first_frame_ns) / 1e6:g} ms): {name}: replay "
                                    f"{got!r}, oracle {value!r}, live engine {engine[name]!r}")
            if problems:
                break
            # the replies the replay counts missed, from the commands the log says were sent,
            # at a live read's own instant: old debts are written off by age at each read,
            # and a step after the last live read (or between two) judges a time the live
            # engine never judged
            if abs(at - live_ns) >= 1000:  # the replay's times are whole µs
                continue
            # Two replies of a device drained together, with the same bytes, are in the
            # log at the drain's one stamp (this recorder stamps with it): a replay cannot
            # tell them from one frame taken twice (a duplicate, ignored), so it matches one
            # reply fewer to the frames that owe them; those devices are not compared either
            replies = {d.name: {s.name: s.freshness.counters.missed for s in d.streams
                                if s.kind == "reply"} for d in replay.system.devices
                       if d.name not in unaccountable and not d.duplicates}
            live_replies = {name: {k: v for k, v in streams.items() if k in replies[name]}
                            for name, streams in run.missed[index].items()
                            if name in replies} \
                if index < len(run.missed) else replies
            # This recorder stamps a received frame with its drain's time, so the replay
            # takes a reply's round trip from the drain, longer than the live engine's from
            # the reply's own stamp, and writes an old debt off at most one read after the
            # live engine did: its count is between the live one of the read before and
            # this one's (so by the next read it has caught up)
            before = run.missed[index - 1] if 0 < index <= len(run.missed) else live_replies
            if any(not before[name][k] <= v <= live_replies[name][k]
                   for name, streams in replies.items() for k, v in streams.items()):
                problems.append(f"replay step at {step.t_s * 1e3:g} ms (live read at "
                                f"{(live_ns - run.first_frame_ns) / 1e6:g} ms): missed replies "
                                f"{replies}, live {live_replies}")
                break
    return problems, compared
