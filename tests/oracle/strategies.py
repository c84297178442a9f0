"""Hypothesis strategies: configurations drawn from every device type under
test, mixing models, node ids (within each type's addressing, small ones
most often so that devices share buses and payload ids), addressing schemes
and one to three buses, with per-device signal ranges, fault schedules,
short and dropped replies, a loop rate, a cycle count, coalescing on or off,
command targets (from a seed) and an action sent mid-run.

canplug's own checks decide which draws are valid (a wire-id collision, a
duplicate payload node id): the test ``assume``-s them away.
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import cache

from hypothesis import strategies as st

from canplug import DeviceType

from oracle import catalog
from oracle.harness import DeviceDraw, Scenario
from oracle.model import load_ranged_db, node_range

__all__ = ["scenarios", "TYPE_NAMES", "schemes_of", "rangeable_signals"]

TYPE_NAMES: tuple[str, ...] = (*catalog.BUNDLED, *catalog.TUTORIAL)
RATES_HZ = (1000.0, 500.0, 200.0, 100.0, 50.0, 20.0, 5.0)

_CODES = {
    # the fault values a simulator may report: named and unnamed codes, clearing (0)
    "code": (0, 1, 2, 3, 4, 5, 6, 9, 255),
    # flags: named bits, an unnamed one (bit 7), the top bit, all of them
    "bitmask": (0, 1, 0x20, 0x4000000, 0x1000001, 0x80, 0x8000_0000, 0xFFFF_FFFF),
}
_FAULT_MODELS = ("actuator", "odrive", "probe_rmd", "probe_sensor")  # simulator models that report a fault schedule
_WIDTHS = (0.5, 7.0, 25.0, 36.0, 100.0, 130.0, 1000.0)


def schemes_of(device_type: DeviceType) -> frozenset[str]:
    """The addressing schemes a device type's messages use."""
    spec = device_type.spec
    out = set()
    for name in spec.messages_used():
        addressing = spec.addressing_of(name)
        assert addressing is not None
        out.add(addressing.scheme)
    return frozenset(out)


def rangeable_signals(type_name: str, device_types: Mapping[str, DeviceType] | None = None,
                      ) -> tuple[str, ...]:
    """``Message.signal`` keys a configuration may give a signal range: the
    unsigned integer signals of feedback messages that feed a state
    interface (not a node-id, match or fault signal)."""
    types = catalog.device_types() if device_types is None else device_types
    return _rangeable(types[type_name])


@cache
def _rangeable(device_type: DeviceType) -> tuple[str, ...]:
    spec = device_type.spec
    db = load_ranged_db(str(spec.dbc), ())
    out: list[str] = []
    for stream in spec.feedback.values():
        addressing = spec.addressing_of(stream.message)
        excluded = set(stream.match) | {f.signal for f in spec.faults.values()}
        if addressing is not None and addressing.signal is not None:
            excluded.add(addressing.signal)
        used = {i.signal for i in spec.state_interfaces.values()}
        for signal in db.get_message_by_name(stream.message).signals:
            if signal.name in used and signal.name not in excluded and not signal.is_float \
                    and not signal.is_signed:
                out.append(f"{stream.message}.{signal.name}")
    return tuple(sorted(set(out)))


@st.composite
def device_draws(draw: st.DrawFn, buses: int, duration_ms: int, types: tuple[str, ...],
                 device_types: Mapping[str, DeviceType]) -> DeviceDraw:
    """One device: type, node id, bus, and what its simulator does."""
    name = draw(st.sampled_from(types))
    device_type = device_types[name]
    low, high = node_range(device_type)
    node = draw(st.one_of(st.integers(low, min(high, low + 9)), st.integers(low, high)))
    bus = draw(st.integers(0, buses - 1))
    ranges: tuple[tuple[str, float, float], ...] = ()
    keys = rangeable_signals(name, device_types)
    if keys and draw(st.integers(0, 3)) == 3:  # (shrinks to none)
        chosen = draw(st.lists(st.sampled_from(keys), min_size=1, max_size=2, unique=True))
        drawn = []
        for key in chosen:
            minimum = draw(st.integers(-200, 200)) / 4
            drawn.append((key, minimum, minimum + draw(st.sampled_from(_WIDTHS))))
        ranges = tuple(drawn)
    faults: tuple[tuple[float, int], ...] = ()
    model = device_type.spec.sim_model
    # the generic model reports a schedule on the faults its type's sim: section names
    scheduled = model in _FAULT_MODELS or (
        model is None and device_type.spec.sim is not None and bool(device_type.spec.sim.faults))
    if device_type.spec.faults and scheduled:
        kind = next(iter(device_type.spec.faults.values())).kind
        faults = tuple(sorted(draw(st.lists(
            st.tuples(st.integers(0, duration_ms).map(lambda ms: ms / 1000),
                      st.sampled_from(_CODES[kind])), max_size=3))))
    short_reply = drop_every = None
    if model == "actuator":
        short_reply = draw(st.integers(0, 5)) == 5
        drop_every = draw(st.one_of(st.none(), st.none(), st.sampled_from((2, 3, 7))))
    silent: tuple[tuple[float, float], ...] = ()
    if draw(st.integers(0, 4)) == 4:  # a window without frames, as if unplugged (shrinks to none)
        start = draw(st.integers(0, duration_ms))
        silent = ((start / 1000, (start + draw(st.integers(1, max(1, duration_ms)))) / 1000),)
    on_stale = draw(st.sampled_from((None, None, "hold", "zero", "disable"))) \
        if device_type.spec.commands else None
    return DeviceDraw(name, node, bus, ranges, faults, bool(short_reply), drop_every, silent,
                      on_stale)


@st.composite
def scenarios(draw: st.DrawFn, max_devices: int = 6, types: tuple[str, ...] = TYPE_NAMES,
              device_types: Mapping[str, DeviceType] | None = None,
              coalesce: bool | None = None) -> Scenario:
    """A whole scenario, of devices of ``types`` (by default every bundled and
    tutorial type); ``coalesce`` fixes ``rx.coalesce`` (default: drawn)."""
    known = catalog.device_types() if device_types is None else device_types
    buses = draw(st.integers(1, 3))
    rate = draw(st.sampled_from(RATES_HZ))
    cycles = draw(st.integers(2, 30))
    duration_ms = round(cycles * 1000 / rate)
    devices = tuple(draw(st.lists(device_draws(buses, duration_ms, types, known), min_size=1,
                                  max_size=max_devices)))
    coalescing = draw(st.booleans()) if coalesce is None else coalesce
    seed = draw(st.integers(0, 2**16))
    act = None
    if draw(st.integers(0, 3)) == 3:
        index = draw(st.integers(0, len(devices) - 1))
        actions = sorted(known[devices[index].type].spec.actions)
        if actions:
            act = (draw(st.integers(0, cycles - 1)), index, draw(st.sampled_from(actions)))
    return Scenario(devices, buses, rate, cycles, coalescing, seed, act)
