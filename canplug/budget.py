"""Bus budget: frames/s and bits/s per bus against its bitrate.

Frame lengths of classic CAN, in bits including the 3-bit interframe space:
``g + 8n + 13`` without stuffing and ``g + 8n + 13 + floor((g + 8n - 1) / 4)``
in the worst case of bit stuffing (Davis et al., "Controller Area Network
(CAN) schedulability analysis"), with ``g = 34`` for 11-bit ids and ``54`` for
29-bit ids and ``n`` data bytes. An 8-byte standard frame is 111 to 135 bits.

Above 100 % nominal load the traffic cannot physically fit: the configuration
is refused with the numbers and the ways out. Above 100 % worst case, or above
the warning threshold of nominal load, it is accepted with a warning.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

from canplug.bus import frame_bits
from canplug.system import CanSystem

__all__ = ["frame_bits", "Flow", "BusBudget", "analyse", "DEFAULT_WARN_LOAD_PERCENT"]

DEFAULT_WARN_LOAD_PERCENT = 70.0


@dataclass(frozen=True)
class Flow:
    """One periodic stream of frames: a device's commands (``tx``) or replies (``rx``)."""

    device: str
    direction: str
    message: str
    data_bytes: int
    extended: bool
    frames_per_s: float

    @property
    def bits_nominal(self) -> int:
        """Bits per frame without stuffing."""
        return frame_bits(self.data_bytes, extended=self.extended)

    @property
    def bits_worst(self) -> int:
        """Bits per frame with worst-case stuffing."""
        return frame_bits(self.data_bytes, extended=self.extended, worst_case=True)


@dataclass
class BusBudget:
    """The load of one bus, nominal and worst case, with its verdict."""

    bus: str
    bitrate: int
    loop_rate_hz: float
    warn_load_percent: float
    flows: list[Flow] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    error: str | None = None

    @property
    def frames_per_s(self) -> float:
        """All frames per second on the bus."""
        return sum(f.frames_per_s for f in self.flows)

    @property
    def bits_per_s_nominal(self) -> float:
        """Bits per second without stuffing."""
        return sum(f.frames_per_s * f.bits_nominal for f in self.flows)

    @property
    def bits_per_s_worst(self) -> float:
        """Bits per second with worst-case stuffing."""
        return sum(f.frames_per_s * f.bits_worst for f in self.flows)

    @property
    def load_percent_nominal(self) -> float:
        """Nominal bits per second as a percentage of the bitrate."""
        return 100.0 * self.bits_per_s_nominal / self.bitrate

    @property
    def load_percent_worst(self) -> float:
        """Worst-case bits per second as a percentage of the bitrate."""
        return 100.0 * self.bits_per_s_worst / self.bitrate

    @property
    def cycle_wire_time_us(self) -> float:
        """Wire time of one cycle's frames (worst case), in microseconds."""
        per_cycle = sum(f.frames_per_s / self.loop_rate_hz * f.bits_worst for f in self.flows)
        return per_cycle / self.bitrate * 1e6

    @property
    def period_us(self) -> float:
        """The loop period, in microseconds."""
        return 1e6 / self.loop_rate_hz

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {
            "bus": self.bus,
            "bitrate": self.bitrate,
            "loop_rate_hz": self.loop_rate_hz,
            "frames_per_s": self.frames_per_s,
            "bits_per_s_nominal": self.bits_per_s_nominal,
            "bits_per_s_worst": self.bits_per_s_worst,
            "load_percent_nominal": self.load_percent_nominal,
            "load_percent_worst": self.load_percent_worst,
            "cycle_wire_time_us": self.cycle_wire_time_us,
            "period_us": self.period_us,
            "flows": [
                {**asdict(f), "bits_nominal": f.bits_nominal, "bits_worst": f.bits_worst,
                 "bits_per_s_nominal": f.frames_per_s * f.bits_nominal,
                 "bits_per_s_worst": f.frames_per_s * f.bits_worst}
                for f in self.flows
            ],
            "warnings": list(self.warnings),
            "error": self.error,
        }


def analyse(system: CanSystem, *, rate_hz: float | None = None) -> list[BusBudget]:
    """Budget of every bus of ``system`` at its loop rate (or ``rate_hz``).

    Command-response devices send and receive at their command rate;
    broadcast messages count at their DBC cycle time; queries at their rate,
    request and response (queries asked once are not periodic and not counted).
    """
    spec = system.spec
    rate = rate_hz if rate_hz is not None else spec.loop.rate_hz
    budgets = {b.name: BusBudget(bus=b.name, bitrate=b.bitrate, loop_rate_hz=rate,
                                 warn_load_percent=b.warn_load_percent) for b in spec.bus_specs}
    for device, dev_spec in zip(system.devices, spec.devices, strict=True):
        flows = budgets[device.bus].flows
        pattern = device.device_type.spec.pattern
        if pattern == "command_response":
            device_rate = rate / dev_spec.divider(spec.loop.rate_hz)
            for direction, route in (("tx", device.command_route), ("rx", device.feedback_route)):
                if route is not None:
                    flows.append(Flow(device.name, direction, route.codec.name,
                                      route.codec.length, route.extended, device_rate))
        for stream in device.streams:
            cycle_ms = stream.route.codec.cycle_time_ms
            if stream.query is None and stream.route is not device.feedback_route and cycle_ms:
                flows.append(Flow(device.name, "rx", stream.route.codec.name,
                                  stream.route.codec.length, stream.route.extended, 1e3 / cycle_ms))
        for query in device.queries:
            if query.spec.rate_hz is None:
                continue
            request = query.request if query.request is not None else query.stream.route
            # a remote frame carries no data bytes
            flows.append(Flow(device.name, "tx", f"{query.spec.name} request",
                              0 if query.request is None else request.codec.length,
                              request.extended, query.spec.rate_hz))
            response = query.stream.route
            flows.append(Flow(device.name, "rx", f"{query.spec.name} response",
                              response.codec.length, response.extended, query.spec.rate_hz))
    for budget in budgets.values():
        _judge(budget)
    return list(budgets.values())


def _judge(budget: BusBudget) -> None:
    nominal = budget.load_percent_nominal
    worst = budget.load_percent_worst
    head = (f"bus {budget.bus}: {budget.frames_per_s:,.0f} frames/s, "
            f"{budget.bits_per_s_nominal / 1e3:,.0f} kbit/s nominal ({nominal:.0f} %), "
            f"{budget.bits_per_s_worst / 1e3:,.0f} kbit/s worst case ({worst:.0f} %) "
            f"of {budget.bitrate / 1e3:,.0f} kbit/s")
    if nominal > 100.0:
        per_cycle_bits = budget.bits_per_s_nominal / budget.loop_rate_hz
        max_rate = budget.bitrate / per_cycle_bits
        buses = math.ceil(budget.bits_per_s_nominal / budget.bitrate)
        budget.error = (
            f"{head}: cannot fit; expected at most 100 % nominal load. Ways out: a loop (or "
            f"command) rate of at most {math.floor(max_rate):,} Hz, or split the devices over "
            f"{buses} buses, or fewer frames per cycle"
        )
        return
    if worst > 100.0:
        budget.warnings.append(f"{head}: may not fit with worst-case bit stuffing")
    elif nominal > budget.warn_load_percent:
        budget.warnings.append(
            f"{head}: above the {budget.warn_load_percent:g} % warning threshold; little room "
            "for retransmissions and diagnostics"
        )
    if budget.cycle_wire_time_us > budget.period_us:
        budget.warnings.append(
            f"bus {budget.bus}: one cycle's frames take {budget.cycle_wire_time_us:.0f} µs on the "
            f"wire (worst case), longer than the {budget.period_us:.0f} µs period"
        )
