"""Bus budget: frames/s and bits/s per bus against its bitrate.

Frame lengths of classic CAN, in bits including the 3-bit interframe space:
``g + 8n + 13`` without stuffing and ``g + 8n + 13 + floor((g + 8n - 1) / 4)``
in the worst case of bit stuffing (Davis et al., "Controller Area Network
(CAN) schedulability analysis"), with ``g = 34`` for 11-bit ids and ``54`` for
29-bit ids and ``n`` data bytes. An 8-byte standard frame is 111 to 135 bits.

CAN FD frames (ISO 11898-1:2015) have two phases. The arbitration phase, at
the nominal bitrate, is ``A + 13`` bits: ``A = 17`` for 11-bit ids (SOF, 11 id
bits, RRS, IDE, FDF, res, BRS) or ``36`` for 29-bit ids (SOF, 11, SRR, IDE,
18, RRS, FDF, res, BRS), and 13 = CRC delimiter, ACK slot, ACK delimiter,
7 EOF, 3 IFS (BRS and the CRC delimiter counted at the nominal rate, the
conservative side). The data phase, at the data bitrate when the frame
switches bitrate (BRS) and at the nominal one otherwise, is ESI 1 + DLC 4 +
``8n`` + stuff count 4 + CRC (17 bits if ``n <= 16``, else 21) + the CRC's
fixed stuff bits (6 for CRC-17, 7 for CRC-21). Worst-case dynamic stuffing
(SOF to the end of the data field) adds ``floor((A - 1) / 4)`` bits to the
arbitration phase and ``floor((A + 5 + 8n - 1) / 4) - floor((A - 1) / 4)``
to the data phase. So that a load stays a share of the bus's time, an FD
frame counts in nominal bit times: ``arbitration + data * bitrate /
data_bitrate``. An 11-bit id, 64-byte frame at 1 / 5 Mbit/s is 30 + 549 bits,
30 µs + 109.8 µs = 139.8 nominal bit times; worst case 34 + 678 bits,
34 µs + 135.6 µs = 169.6. Classic frames on an FD bus stay classic.

Above 100 % nominal load the traffic cannot physically fit: the configuration
is refused with the numbers and the ways out. Above 100 % worst case, or above
the warning threshold of nominal load, it is accepted with a warning.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from functools import cached_property
from typing import Any

from canplug.frame_timing import (
    FdFrameBits,
    fd_frame_bits,
    frame_bit_times,
    frame_bits,
    frame_time_ns,
)
from canplug.device_parts import Route
from canplug.config_model import BusSpec
from canplug.system import CanSystem

__all__ = ["frame_bits", "fd_frame_bits", "frame_bit_times", "frame_time_ns", "FdFrameBits", "Flow",
           "BusBudget", "analyse", "DEFAULT_WARN_LOAD_PERCENT"]

DEFAULT_WARN_LOAD_PERCENT = 70.0


@dataclass(frozen=True)
class Flow:
    """One periodic stream of frames: a device's commands (``tx``) or replies (``rx``).

    ``fd`` marks CAN FD frames; ``bitrate`` and ``data_bitrate`` are the bus's
    rates when they switch bitrate (BRS), ``None`` otherwise. Bits are nominal
    bit times (:func:`~canplug.frame_timing.frame_bit_times`): whole bits for classic
    frames and FD frames without a switch.
    """

    device: str
    direction: str
    message: str
    data_bytes: int
    extended: bool
    frames_per_s: float
    fd: bool = False
    bitrate: int | None = None
    data_bitrate: int | None = None

    @cached_property
    def bits_nominal(self) -> float:
        """Bits per frame without stuffing (nominal bit times)."""
        return frame_bit_times(self.data_bytes, extended=self.extended, fd=self.fd,
                               bitrate=self.bitrate, data_bitrate=self.data_bitrate)

    @cached_property
    def bits_worst(self) -> float:
        """Bits per frame with worst-case stuffing (nominal bit times)."""
        return frame_bit_times(self.data_bytes, extended=self.extended, worst_case=True, fd=self.fd,
                               bitrate=self.bitrate, data_bitrate=self.data_bitrate)


@dataclass
class BusBudget:
    """The load of one bus, nominal and worst case, with its verdict.

    On a CAN FD bus (``fd``) bits are nominal bit times, so loads stay a
    share of the bus's time against ``bitrate``; ``data_bitrate`` is the FD
    data-phase bitrate, if any.
    """

    bus: str
    bitrate: int
    loop_rate_hz: float
    warn_load_percent: float
    flows: list[Flow] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    error: str | None = None
    fd: bool = False
    data_bitrate: int | None = None

    @property
    def rate_text(self) -> str:
        """The bus's rates for people: ``1,000 kbit/s``, or with CAN FD
        ``1,000 kbit/s, CAN FD data 5,000 kbit/s``."""
        text = f"{self.bitrate / 1e3:,.0f} kbit/s"
        if self.fd:
            text += (", CAN FD" if self.data_bitrate is None
                     else f", CAN FD data {self.data_bitrate / 1e3:,.0f} kbit/s")
        return text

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
            "fd": self.fd,
            "data_bitrate": self.data_bitrate,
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
    """Budget of every bus of ``system`` at its loop rate (or ``rate_hz``),
    following each message's role: a command counts at its rate (the loop
    rate over its divider), with its reply at the same rate if it has one
    (fire-and-forget commands add no reply frames); a broadcast at its period
    (declared, or the DBC's cycle time); a periodic query at its rate, request
    and response (queries asked once are not periodic and not counted).
    Actions are not periodic and not counted.
    """
    spec = system.spec
    rate = rate_hz if rate_hz is not None else spec.loop.rate_hz
    buses = {b.name: b for b in spec.bus_specs}
    budgets = {b.name: BusBudget(bus=b.name, bitrate=b.bitrate, loop_rate_hz=rate,
                                 warn_load_percent=b.warn_load_percent, fd=b.fd,
                                 data_bitrate=b.data_bitrate) for b in spec.bus_specs}
    for device in system.devices:
        flows = budgets[device.bus].flows
        bus = buses[device.bus]
        for command in device.command_messages:
            command_rate = rate / system.scheduler.divider(device, command)
            flows.append(_flow(device.name, "tx", command.route.codec.name, command.route, bus,
                               command_rate))
            if command.reply is not None:
                flows.append(_flow(device.name, "rx", command.reply.route.codec.name,
                                   command.reply.route, bus, command_rate))
        for stream in device.streams:
            if stream.kind == "broadcast" and stream.period_ns:
                flows.append(_flow(device.name, "rx", stream.route.codec.name, stream.route, bus,
                                   1e9 / stream.period_ns))
        for query in device.queries:
            query_rate = query.spec.rate_hz
            if query_rate is None:
                continue
            name = f"{query.name} request"
            if query.request is None:
                # a remote frame (always classic) carries no data bytes
                flows.append(Flow(device.name, "tx", name, 0, query.stream.route.extended, query_rate))
            else:
                flows.append(_flow(device.name, "tx", name, query.request, bus, query_rate))
            flows.append(_flow(device.name, "rx", f"{query.name} response", query.stream.route,
                               bus, query_rate))
    for budget in budgets.values():
        _judge(budget)
    return list(budgets.values())


def _flow(device: str, direction: str, message: str, route: Route, bus: BusSpec,
          frames_per_s: float) -> Flow:
    """The flow of ``route``'s frames, in its frame format on ``bus``."""
    switch = route.fd and route.bitrate_switch
    return Flow(device, direction, message, route.codec.length, route.extended, frames_per_s,
                fd=route.fd, bitrate=bus.bitrate if switch else None,
                data_bitrate=bus.data_bitrate if switch else None)


def _judge(budget: BusBudget) -> None:
    nominal = budget.load_percent_nominal
    worst = budget.load_percent_worst
    head = (f"bus {budget.bus}: {budget.frames_per_s:,.0f} frames/s, "
            f"{budget.bits_per_s_nominal / 1e3:,.0f} kbit/s nominal ({nominal:.0f} %), "
            f"{budget.bits_per_s_worst / 1e3:,.0f} kbit/s worst case ({worst:.0f} %) "
            f"of {budget.rate_text}")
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
    # One warning per bus: one cycle's wire time (worst case) is the worst-case
    # load times the period, so "longer than the period" is the same fact as a
    # worst-case load above 100 %, said once, with both figures.
    if worst > 100.0:
        budget.warnings.append(
            f"{head}: may not fit with worst-case bit stuffing (one cycle's frames take up to "
            f"{budget.cycle_wire_time_us:,.0f} µs on the wire, in a {budget.period_us:,.0f} µs "
            f"period)")
    elif nominal > budget.warn_load_percent:
        budget.warnings.append(
            f"{head}: above the {budget.warn_load_percent:g} % warning threshold; little room "
            "for retransmissions and diagnostics"
        )
