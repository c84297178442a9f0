"""Pydantic models of a system configuration: bus, loop, transmit and receive
settings, devices, the demo controller, the simulator switch and the ``ros2``
section (its model in :mod:`canplug.ros2_spec`).

These are plain data, validated field by field; :mod:`canplug.config` loads
them from YAML and adds the checks that need the plugin registry.

Every number has a physical bound, said in the error when it is broken
(``expected at most 3600000 ms (1 h), found 1e+20``): a value past it is a
mistake, and would overflow a conversion (``1e303`` ms in nanoseconds), make
a period or a timeout absurd, or make the simulator's integration diverge.
Floats are finite (``allow_inf_nan=False``) everywhere.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Annotated, Any, Literal

import can
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator, model_validator

from canplug.device_type_spec import (AddressingSpec, InterfaceScale, LocatedValueError, OnStale,
                                      SignalRange)
from canplug.ros2_spec import Ros2Config

__all__ = [
    "LocatedValueError",
    "MAX_TIMEOUT_MS",
    "MIN_TIMEOUT_MS",
    "MIN_RATE_HZ",
    "MAX_RATE_HZ",
    "MAX_SCHEDULE_S",
    "MAX_MAGNITUDE",
    "MAX_COUNT",
    "MAX_DEVICES",
    "MAX_BUSES",
    "SIM_STEP_S",
    "SIM_MAX_KP",
    "SIM_MAX_KD",
    "sim_min_inertia",
    "FaultInjectionSpec",
    "BusSpec",
    "LoopSpec",
    "TxSpec",
    "RxSpec",
    "TimingSpec",
    "PolicyOverride",
    "SimSpec",
    "ConverterSpec",
    "BusSimSpec",
    "DeviceSpec",
    "TrajectorySpec",
    "SystemSpec",
]

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _num(value: float) -> str:
    """A bound or a found value as written: ``3600000``, ``0.25``, ``1e+20``."""
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        return str(int(value))
    return repr(value)


def _within(low: float | None, high: float | None, unit: str = "", *, low_note: str = "",
            high_note: str = "") -> AfterValidator:
    """A validator of ``low <= value <= high`` whose error says the bound in
    its unit (and a note, such as ``1 h``): ``expected at most 3600000 ms (1 h),
    found 1e+20``. It runs after the field's own constraints (``gt=0``), so
    those keep their messages."""
    return AfterValidator(_bound_check(low, high, unit, low_note=low_note, high_note=high_note))


def _bound_check(low: float | None, high: float | None, unit: str = "", *, low_note: str = "",
                 high_note: str = "") -> Callable[[float], float]:
    """The check of :func:`_within`: returns the value or raises ValueError."""
    unit = f" {unit}" if unit else ""

    def check(value: float) -> float:
        if low is not None and value < low:
            note = f" ({low_note})" if low_note else ""
            raise ValueError(f"expected at least {_num(low)}{unit}{note}, found {_num(value)}")
        if high is not None and value > high:
            note = f" ({high_note})" if high_note else ""
            raise ValueError(f"expected at most {_num(high)}{unit}{note}, found {_num(value)}")
        return value
    return check


# Bounds shared by several fields.
MAX_TIMEOUT_MS = 3_600_000.0
"""Longest timeout: an hour. A longer one is a unit mistake, and 1e303 ms
overflows the nanosecond clock."""
MIN_TIMEOUT_MS = 0.1
"""Shortest timeout: 100 µs, the shortest a host loop can judge."""
MIN_RATE_HZ = 0.01
"""Slowest loop or command rate: one cycle per 100 s."""
MAX_RATE_HZ = 100_000.0
"""Fastest loop or command rate: 100 kHz (a CAN bus carries at most ~16,000
classic 8-byte frames a second at 1 Mbit/s)."""
MAX_SCHEDULE_S = 1_000_000.0
"""Latest time of a fault-injection or simulator schedule: about 11.6 days."""
MAX_MAGNITUDE = 1e9
"""Largest magnitude of a value with no physical scale of its own (a command
value, a signal range, a demo controller's offset or gain)."""
MAX_COUNT = 1_000_000
"""Largest count (frames per read, missed replies, ...)."""
MAX_DEVICES = 20_000
"""Most devices of one configuration: twice the 10,000 ``canplug check``
takes 3 s of CPU for (docs/performance.md), far past what one loop can serve
each cycle (a device costs microseconds of a period)."""
MAX_BUSES = 1_000
"""Most buses of one configuration: far past the CAN interfaces one machine
has; each costs a python-can bus, an executor and, with ``rx.mode: thread``,
a thread."""

# The constraints sit inside the Annotated, before the bound, so that they are
# checked first (keeping pydantic's words for 0 and negatives) also when the
# field is optional.
_Timeout = Annotated[float, Field(gt=0),
                     _within(MIN_TIMEOUT_MS, MAX_TIMEOUT_MS, "ms", high_note="1 h")]
_Rate = Annotated[float, Field(gt=0), _within(MIN_RATE_HZ, MAX_RATE_HZ, "Hz",
                                              low_note="one per 100 s", high_note="100 kHz")]
_ScheduleTime = Annotated[float, _within(None, MAX_SCHEDULE_S, "s", high_note="about 11.6 days")]
_Magnitude = Annotated[float, _within(-MAX_MAGNITUDE, MAX_MAGNITUDE)]
_Count = Annotated[int, Field(ge=1), _within(None, MAX_COUNT)]
_Backoff = Annotated[float, Field(gt=0), _within(0.001, 3600.0, "s", low_note="1 ms",
                                                 high_note="1 h")]

# The simulator (canplug/sim/actuator.py) integrates a joint with semi-implicit
# Euler in steps of at most SIM_STEP_S, under a PD law whose gains come from
# the command frames: up to SIM_MAX_KP and SIM_MAX_KD (the MIT protocol's
# ranges, which the codec clamps to). See SimSpec for the inertia this needs.
SIM_STEP_S = 0.25e-3
SIM_MAX_KP = 500.0
SIM_MAX_KD = 5.0


def sim_min_inertia(damping: float) -> float:
    """The least inertia (kg m²) the simulator integrates stably with this
    damping (N m s/rad).

    One step of h of ``I dv/dt = -kp x - (kd + c) v``, semi-implicit Euler
    (v first, then x with the new v), is linear in (x, h v) with the matrix
    ``[[1 - a, 1 - b], [-a, 1 - b]]``, ``a = h² kp / I``, ``b = h (kd + c) / I``:
    trace ``2 - a - b``, determinant ``1 - b``. Both eigenvalues are inside the
    unit circle (Jury) when ``b < 2`` and ``a + 2 b < 4``, that is when
    ``I > h (h kp + 2 (kd + c)) / 4``. With h = 0.25 ms, kp = 500, kd = 5 that
    is 6.3e-4 + 1.25e-4 c kg m²; twice that is asked, for a margin (the
    default 0.01 kg m² is far above it). Below it the velocity grows tenfold a
    step (inertia 1e-6: damping alone gives ``1 - h c / I = -11.5``) and the
    simulation is NaN within milliseconds. Torque clamping bounds the PD part
    but not the damping, so the bound is needed even for saturated commands.
    """
    return 2 * SIM_STEP_S * (SIM_STEP_S * SIM_MAX_KP + 2 * (SIM_MAX_KD + damping)) / 4


def _check_joint(value: str | None) -> str | None:
    """A joint name that ``<joint>/<interface>`` can be built from and split back."""
    if value is None:
        return value
    if not value:
        raise ValueError("expected a joint name, found an empty string")
    if "/" in value:
        raise ValueError(f"expected a joint name without '/' (interfaces are named "
                         f"<joint>/<interface>), found {value!r}")
    if not value.isprintable() or value != value.strip():
        raise ValueError(f"expected a joint name of printable characters without surrounding "
                         f"spaces, found {value!r}")
    return value


def _check_bus_name(value: str) -> str:
    if not value or not value.isprintable() or value != value.strip() or "/" in value:
        raise ValueError(f"expected a bus name of printable characters (not empty, no '/', no "
                         f"surrounding spaces), found {value!r}")
    return value


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def _identifier(value: str) -> str:
    if not _NAME.match(value):
        raise ValueError(f"expected an identifier ([A-Za-z_][A-Za-z0-9_]*), found {value!r}")
    return value


class FaultInjectionSpec(_Strict):
    """Faults injected into a bus on a schedule (seconds since it was configured):
    ``down`` windows (the bus is gone: every call fails and reopening fails),
    ``send_errors`` windows (each send fails with "transmit buffer full"),
    ``recv_errors`` windows (each receive fails)."""

    down: list[tuple[_ScheduleTime, _ScheduleTime]] = Field(default_factory=list)
    send_errors: list[tuple[_ScheduleTime, _ScheduleTime]] = Field(default_factory=list)
    recv_errors: list[tuple[_ScheduleTime, _ScheduleTime]] = Field(default_factory=list)

    @model_validator(mode="after")
    def _windows(self) -> FaultInjectionSpec:
        for key in ("down", "send_errors", "recv_errors"):
            for index, (start, end) in enumerate(getattr(self, key)):
                if not 0 <= start < end:
                    raise _located(f"expected 0 <= start_s < end_s, found [{start}, {end}]", key, index)
        return self


# ---- the simulated bus (``bus.sim``): wire time and a USB-CAN converter ------

_Frames = Annotated[int, Field(ge=1), _within(None, MAX_COUNT, "frames")]
_Micros = Annotated[float, Field(ge=0), _within(None, 1_000_000.0, "µs", high_note="1 s")]


class ConverterSpec(_Strict):
    """A USB-CAN converter between the host and the simulated bus
    (``bus.sim.converter``; see docs/simulation.md).

    Frames the host sends wait in ``host_queue`` (the host's USB driver) until
    the next USB poll, every ``poll_interval_us``; each poll moves up to
    ``frames_per_poll`` of them (``None``: all) into the converter's
    ``buffer``, which its CAN controller drains onto the wire at the bus's
    bitrate. A frame finding ``host_queue`` or ``buffer`` full is dropped and
    counted. Frames from the bus wait in ``rx_buffer`` and reach the host at
    the polls, in bursts, likewise at most ``frames_per_poll`` a poll."""

    poll_interval_us: Annotated[float, Field(gt=0),
                                _within(1.0, 100_000.0, "µs", high_note="100 ms")] = 1000.0
    host_queue: _Frames = 64
    frames_per_poll: _Frames | None = None
    buffer: _Frames = 16
    rx_buffer: _Frames = 64
    drift_ppm: Annotated[float, Field(allow_inf_nan=False),
                         _within(-10_000.0, 10_000.0, "ppm", low_note="-1 %", high_note="1 %")] = 0.0
    """The converter's clock against the host's: its polls come every
    ``poll_interval_us * (1 + drift_ppm / 1e6)`` of the host's time, so the
    host's cycles meet the polls at a phase that moves (a real converter's
    crystal is not the host's; ``canplug tune --fast`` sets it to sweep a
    poll per step when it is unset, see docs/tuning.md)."""


class BusSimSpec(_Strict):
    """How the simulated side models a bus (``bus.sim``, with ``simulate:
    true`` or ``canplug sim``).

    ``wire``: frames occupy the wire for their length at the bus's bitrate
    (``frame_bits``: ``worst_case`` bit stuffing, the bus budget's upper
    length, or ``nominal``, no stuffing), the lowest id wins arbitration, and
    a receiver sees a frame only once it is complete, stamped then. Off (the
    default without a converter), frames arrive the moment they are sent.
    ``tx_queue``: depth of the host's CAN controller queue on a direct bus (a
    send finding it full is refused, as SocketCAN's ENOBUFS, and retried until
    the frame timeout, in a simulation pumped inline; across a transport, where
    the simulated side cannot refuse a send, dropped and counted). ``converter``: a USB-CAN
    converter between host and bus (it needs the wire: ``wire`` is on with it)."""

    wire: bool | None = None
    frame_bits: Literal["worst_case", "nominal"] = "worst_case"
    tx_queue: _Frames = 10
    converter: ConverterSpec | None = None

    @model_validator(mode="after")
    def _converter_on_wire(self) -> BusSimSpec:
        if self.converter is not None and self.wire is False:
            raise _located("a converter drains its buffer at the bus's bitrate: expected wire: "
                           "true (or unset) with a converter, found wire: false", "wire")
        return self

    @property
    def timed(self) -> bool:
        """Whether frames take wire time (``wire``, or a converter)."""
        return bool(self.wire) or self.converter is not None


class BusSpec(_Strict):
    """A CAN bus, opened with python-can: ``interface``, ``channel``, ``bitrate``,
    plus any other python-can keyword arguments under ``options``.

    ``fd: true`` makes it a CAN FD bus (opened with python-can's ``fd=True``):
    DBC messages marked CAN FD, or longer than 8 bytes, are allowed on it and
    go out as FD frames; classic messages stay classic frames. ``data_bitrate``
    (python-can's ``data_bitrate=...``) is the FD data-phase bitrate; when it
    is above ``bitrate``, FD frames switch to it (BRS)."""

    name: str = "can0"
    interface: str = "virtual"
    channel: str | int = "canplug"
    bitrate: int = Field(default=1_000_000, gt=0, le=8_000_000)
    """Nominal (arbitration-phase) bitrate, bit/s."""
    fd: bool = False
    """Whether the bus is CAN FD."""
    data_bitrate: int | None = Field(default=None, gt=0, le=12_000_000)
    """CAN FD data-phase bitrate, bit/s (at least ``bitrate``; only with ``fd``)."""
    options: dict[str, Any] = Field(default_factory=dict)
    warn_load_percent: float = Field(default=70.0, gt=0, le=100)
    max_frames_per_cycle: _Count | None = None
    """Per-cycle frame budget of ``write()`` on this bus: devices due beyond it
    wait for the next cycle, first in line then (counted as deferred)."""
    reopen_backoff_s: tuple[_Backoff, _Backoff] = (0.1, 5.0)
    """First and longest wait between attempts to reopen a lost bus (doubling),
    each 1 ms to 1 h, the first no longer than the longest."""
    inject: FaultInjectionSpec | None = None
    sim: BusSimSpec = BusSimSpec()
    """The simulated side's model of this bus (see :class:`BusSimSpec`)."""
    parameters: dict[str, _Magnitude] = Field(default_factory=dict)
    """Device parameters for every device of this bus whose type declares
    them (the host's CAN id, a J1939 source address: ``{host_id: 0xFD}``);
    a device's own ``parameters`` come first."""

    @field_validator("name")
    @classmethod
    def _printable_name(cls, value: str) -> str:
        return _check_bus_name(value)

    @field_validator("interface")
    @classmethod
    def _known_interface(cls, value: str) -> str:
        if value not in can.interfaces.VALID_INTERFACES:
            known = ", ".join(sorted(can.interfaces.VALID_INTERFACES))
            raise ValueError(f"expected a python-can interface ({known}), found {value!r}")
        return value

    @field_validator("options")
    @classmethod
    def _no_duplicates(cls, value: dict[str, Any]) -> dict[str, Any]:
        for key in ("interface", "channel", "bitrate", "fd", "data_bitrate"):
            if key in value:
                raise ValueError(f"{key!r} belongs beside 'options', not inside it")
        return value

    @model_validator(mode="after")
    def _fd(self) -> BusSpec:
        first, longest = self.reopen_backoff_s
        if first > longest:
            raise _located(f"expected [first, longest] with first <= longest, found "
                           f"[{_num(first)}, {_num(longest)}]", "reopen_backoff_s")
        if self.data_bitrate is not None:
            if not self.fd:
                raise _located(f"data_bitrate is the CAN FD data-phase bitrate: expected fd: true "
                               f"beside it, found fd: false (data_bitrate {self.data_bitrate})",
                               "data_bitrate")
            if self.data_bitrate < self.bitrate:
                raise _located(f"expected a data bitrate of at least the bitrate {self.bitrate}, "
                               f"found {self.data_bitrate}", "data_bitrate")
        return self

    @property
    def bitrate_switch(self) -> bool:
        """Whether CAN FD frames switch to a faster data bitrate (BRS)."""
        return self.fd and self.data_bitrate is not None and self.data_bitrate > self.bitrate


class LoopSpec(_Strict):
    """The control loop."""

    rate_hz: _Rate = 1000.0


class TxSpec(_Strict):
    """Transmit settings: mode, pacing between frames of one write, per-frame timeout.

    ``blocking``: ``write()`` sends the whole plan, waiting between frames.
    ``scheduled``: ``write()`` returns at once; the frames go out at their
    offsets from the control loop's idle time (or a :class:`ScheduledTxThread`).
    """

    mode: Literal["blocking", "scheduled"] = "blocking"
    inter_frame_delay_us: float = Field(default=0.0, ge=0, le=100_000)
    frame_timeout_ms: float = Field(default=1.0, gt=0, le=10_000)
    command_timeout_ms: _Timeout | None = None
    """Command watchdog: if ``write()`` is not called for this long, the
    devices' zero command and safe frames are sent on their own."""


class RxSpec(_Strict):
    """Receive settings.

    ``poll``: ``read()`` drains each bus, non-blocking, at most
    ``max_frames_per_read`` frames from each, all within ``time_budget_us``. ``thread``: a thread
    per bus receives as frames arrive and updates the cache under a lock;
    ``read()`` only takes a snapshot.
    """

    mode: Literal["poll", "thread"] = "poll"
    switch_interval_us: Annotated[float, Field(gt=0),
                                  _within(1, 1_000_000, "µs", high_note="1 s")] | None = 100.0
    """With ``thread``: the interpreter's thread switch interval while the
    system is configured (``sys.setswitchinterval``; Python's default is
    5000 µs, too long for a receive thread to keep up while the loop spins).
    ``None`` leaves it alone."""
    max_frames_per_read: Annotated[int, Field(gt=0), _within(None, MAX_COUNT)] = 1000
    """Most frames one ``read()`` takes from each bus."""
    time_budget_us: Annotated[float, Field(gt=0),
                              _within(1, 1_000_000, "µs", high_note="1 s")] | None = None
    """Most time one ``read()`` spends draining, shared between the buses
    (they are drained in turn, a different one first each read, so a backlog
    on one does not take it all). Unset: 500 µs, or a quarter of the cycle
    when that is longer, the cycle being the period ``read()`` is given or
    the time since the last ``read()`` when longer (a loop slower than its
    rate drains for longer)."""
    coalesce: bool = True
    """With ``poll``: of the frames one drain finds of one kind (one wire id,
    one node of a payload-routed id, one multiplexer value or ``match`` of
    the streams it feeds), decode only the newest; the others are counted in
    the bus's ``coalesced`` and in their stream's ``coalesced`` (they came,
    and a reply among them answered). A frame whose fault signals differ from
    the newer one's is decoded, in order, not coalesced. A device type with
    ``every_frame`` is never coalesced."""


class TimingSpec(_Strict):
    """How precise waits are, and what the process asks of the OS for it.

    Waits sleep until a spin threshold before their deadline, then spin. The
    threshold adapts to the sleep lateness observed (``spin_quantile`` of it,
    at most ``spin_max_us``) unless ``spin_us`` fixes it; the waits between
    paced frames use these, the control loop's wait for its next cycle the
    ``cycle_`` pair (and ``spin_us`` too, when set). The rest are Linux
    real-time settings, held while the engine runs and undone after; one that
    the OS refuses is reported (a warning, and ``timing`` in the snapshot),
    never fatal.
    """

    spin_quantile: float = Field(default=0.9, gt=0, le=1)
    """Share of sleeps the adaptive threshold covers: higher is more precise
    and spins longer."""
    spin_us: float | None = Field(default=None, ge=0, le=10_000)
    """A fixed spin threshold instead of the adaptive one."""
    spin_max_us: float = Field(default=200.0, ge=10, le=10_000)
    """Ceiling of the adaptive threshold, so a machine's rare long stalls do not
    make every wait spin."""
    cycle_spin_quantile: float = Field(default=0.99, gt=0, le=1)
    """The same for the control loop's wait until its next cycle, the wait its
    period precision depends on: a wake-up late by more than the cycle's idle
    time is an overrun, so by default it covers 99 % of sleeps."""
    cycle_spin_max_us: float = Field(default=1000.0, ge=10, le=10_000)
    """Ceiling of the cycle wait's adaptive threshold."""
    timer_slack_ns: int | None = Field(default=1, ge=1, le=1_000_000_000)
    """Timer slack of the loop's thread (``prctl(PR_SET_TIMERSLACK)``,
    unprivileged; threads it starts afterwards inherit it); ``None`` keeps the
    OS default (50 µs)."""
    cpu_latency_us: int | None = Field(default=None, ge=0, le=2_000_000_000)
    """Hold a PM QoS CPU wake-up latency request (``/dev/cpu_dma_latency``)
    while running: 0 keeps the CPUs out of deep idle states so timed wake-ups
    come sooner, at the cost of power. Needs root or write access to the device."""
    priority: int | None = Field(default=None, ge=1, le=99)
    """Run the control loop's thread under ``SCHED_FIFO`` at this priority
    (ros2_control uses 50); threads it starts afterwards do not inherit it.
    Needs root or ``CAP_SYS_NICE`` / an rtprio limit."""
    lock_memory: bool = False
    """``mlockall`` the process so no page fault stalls the loop. Needs root,
    ``CAP_IPC_LOCK`` or an unlimited memlock limit (under a finite one, later
    allocations beyond it fail)."""


class PolicyOverride(_Strict):
    """Per-device overrides of the device type's policy defaults
    (:class:`~canplug.device_type.PolicySpec`); unset keys keep the type's value."""

    stale_timeout_ms: _Timeout | None = None
    lost_timeout_ms: _Timeout | None = None
    max_missed: _Count | None = None
    max_late: _Count | None = None
    recover_after: _Count | None = None
    on_stale: OnStale | None = None


class SimSpec(_Strict):
    """Parameters of a simulated device (used with ``simulate: true``).

    ``inertia`` must be at least :func:`sim_min_inertia` of ``damping`` (about
    1.3e-3 kg m² at the default damping), so the simulator's integration is
    stable."""

    inertia: Annotated[float, _within(None, 1000.0, "kg m²")] = \
        Field(default=0.01, gt=0, description="kg m^2 at the output")
    damping: Annotated[float, _within(None, 1000.0, "N m s/rad")] = \
        Field(default=0.05, ge=0, description="N m s / rad")
    initial_position: _Magnitude = 0.0
    ambient_temperature_c: Annotated[float, _within(-273.15, 500.0, "°C",
                                                    low_note="absolute zero")] = 25.0
    short_reply: bool = Field(default=False, description="send 6-byte replies like some firmware")
    silent: list[tuple[_ScheduleTime, _ScheduleTime]] = Field(
        default_factory=list, description="[start_s, end_s] windows without replies")
    drop_every: Annotated[int, Field(ge=2), _within(None, 1_000_000_000)] | None = Field(
        default=None, description="drop every N-th reply")
    fault: list[tuple[_ScheduleTime, int]] = Field(
        default_factory=list, description="[start_s, code]: report this fault code (or bit mask) from then on")
    # the device's firmware (canplug/sim/firmware.py)
    rx_fifo: _Frames | None = None
    """Frames the device holds unparsed, the one it is parsing included; a
    frame arriving to a full FIFO is dropped and counted. ``None``: unbounded."""
    parse_time_us: _Micros = 0.0
    """Time the firmware takes to parse one frame (it drains its FIFO one
    frame per parse time; commands take effect when parsed)."""
    reply_latency_us: _Micros = 0.0
    """Time from a frame's parse to its reply entering the TX queue."""
    rx_accept: Literal["own", "all"] = "own"
    """Which frames reach the firmware's FIFO: ``own``, those addressed to the
    device (its controller's acceptance filter); ``all``, every frame on the
    bus, each costing a parse (firmware that filters in software)."""
    tx_queue: _Frames = 8
    """Depth of the device's CAN TX queue (on a simulated wire): a reply or
    broadcast finding it full is dropped and counted."""
    lag_ms: Annotated[float, Field(ge=0), _within(None, 3_600_000.0, "ms", high_note="1 h")] = 20.0
    """Generic model: time constant of its position and velocity laws (the
    drive's own loop as a first-order lag to its target), and of the lag by
    which a state interface follows the same-named command interface (0: at
    once)."""

    @property
    def firmware_limited(self) -> bool:
        """Whether the firmware model has a limit (FIFO depth, parse time, latency)."""
        return self.rx_fifo is not None or self.parse_time_us > 0 or self.reply_latency_us > 0

    @model_validator(mode="after")
    def _windows(self) -> SimSpec:
        least = sim_min_inertia(self.damping)
        if self.inertia < least:
            raise _located(
                f"expected at least {least:.3g} kg m² with damping {_num(self.damping)} N m s/rad "
                f"(the simulator's {SIM_STEP_S * 1e3:g} ms steps with kp up to {SIM_MAX_KP:g}, "
                f"kd up to {SIM_MAX_KD:g} diverge below it), found {_num(self.inertia)}", "inertia")
        for index, (start, end) in enumerate(self.silent):
            if not 0 <= start < end:
                raise _located(f"expected 0 <= start_s < end_s, found [{start}, {end}]",
                               "silent", index)
        for index, (_, code) in enumerate(self.fault):
            if not 0 <= code < 1 << 64:  # a code byte, or a bit mask of up to 64 flags
                raise _located(f"expected a fault code or bit mask 0..2**64-1, found {code}",
                               "fault", index)
        return self


class DeviceSpec(_Strict):
    """One device on a bus."""

    name: str
    type: str
    node_id: int = Field(ge=0, le=0x1FFF_FFFF, strict=True)  # `true` is not node 1
    joint: str | None = None
    bus: str | None = None
    command_rate_hz: _Rate | None = None
    policy: PolicyOverride = PolicyOverride()
    command_defaults: dict[str, _Magnitude] = Field(default_factory=dict)
    out_of_range: dict[str, Literal["clamp", "reject"]] = Field(default_factory=dict)
    signal_ranges: dict[str, SignalRange] = Field(default_factory=dict)
    interface_scales: dict[str, InterfaceScale] = Field(default_factory=dict)
    """Interface name -> this device's own ``scale`` and ``offset`` of it (its
    state and its command interface of that name alike), over the device
    type's: a constant of the device, such as the torque constant that makes a
    current an effort (``{effort: {scale: 2.6}}``, N·m per A)."""
    message_addressing: dict[str, AddressingSpec] = Field(default_factory=dict)
    """DBC message -> this device's own addressing of it, over the device
    type's: a setting of the device itself, such as the master id a Damiao
    motor answers on (``{DM_Feedback: {scheme: fixed, wire_id: 0x11}}``)."""
    parameters: dict[str, _Magnitude] = Field(default_factory=dict)
    """This device's values of its type's device parameters (``{host_id:
    0xFD}``), over its bus's ``parameters`` and the type's defaults."""
    sim: SimSpec = Field(default_factory=SimSpec)  # a new one is 4x cheaper than a copy (10,000 devices)

    @field_validator("name")
    @classmethod
    def _check_name(cls, value: str) -> str:
        return _identifier(value)

    @field_validator("joint")
    @classmethod
    def _joint_name(cls, value: str | None) -> str | None:
        return _check_joint(value)

    def divider(self, loop_rate_hz: float) -> int:
        """Send commands every ``divider`` loop cycles (1 without a command rate)."""
        if self.command_rate_hz is None:
            return 1
        return max(1, round(loop_rate_hz / self.command_rate_hz))

    @property
    def joint_name(self) -> str:
        """The joint this device drives; defaults to the device name."""
        return self.joint if self.joint is not None else self.name


class TrajectorySpec(_Strict):
    """A demo-controller target for one joint: ``hold`` a position or follow
    ``offset + amplitude * sin(2 pi frequency_hz t + phase)``."""

    kind: Literal["hold", "sine"] = "hold"
    offset: _Magnitude = 0.0
    amplitude: _Magnitude = 0.0
    frequency_hz: Annotated[float, _within(None, 1000.0, "Hz")] = Field(default=0.5, gt=0)
    phase_deg: Annotated[float, _within(-360.0, 360.0, "degrees")] = 0.0
    kp: _Magnitude = Field(default=20.0, ge=0)
    kd: _Magnitude = Field(default=1.0, ge=0)


class SystemSpec(_Strict):
    """A whole configuration file.

    One bus (``bus``) or several (``buses``, each named; every device then
    says which with ``bus``). :attr:`bus_specs` is the list either way.
    """

    bus: BusSpec | None = None
    buses: list[BusSpec] = Field(default_factory=list)
    loop: LoopSpec = LoopSpec()
    tx: TxSpec = TxSpec()
    rx: RxSpec = RxSpec()
    timing: TimingSpec = TimingSpec()
    devices: list[DeviceSpec] = Field(min_length=1)
    controller: dict[str, TrajectorySpec] = Field(default_factory=dict)
    simulate: bool = False
    ros2: Ros2Config | None = None
    """ROS 2 (``docs/ros2.md``): with the section, ``canplug run`` plays the
    robot side of ros2_control's topic-based hardware interface instead of
    running the demo controller (``--no-ros2``: not)."""
    device_types: list[str] = Field(default_factory=list)
    """YAML device-type files (relative to the configuration file), for device
    types that need no Python."""

    @field_validator("devices", "buses", mode="before")
    @classmethod
    def _bounded_count(cls, value: Any, info: Any) -> Any:
        # counted before each entry is validated: 10^6 entries are refused at once,
        # not after a minute of validating them
        bound = MAX_DEVICES if info.field_name == "devices" else MAX_BUSES
        if isinstance(value, list) and len(value) > bound:
            raise ValueError(f"expected at most {bound:,} {info.field_name} (canplug check "
                             f"and run are measured up to 10,000 devices), found {len(value):,}")
        return value

    @property
    def bus_specs(self) -> list[BusSpec]:
        """Every bus of the system, in configuration order."""
        if self.buses:
            return list(self.buses)
        return [self.bus if self.bus is not None else BusSpec()]

    def bus_of(self, device: DeviceSpec) -> str:
        """The name of the bus ``device`` is on."""
        return device.bus if device.bus is not None else self.bus_specs[0].name

    @model_validator(mode="after")
    def _buses(self) -> SystemSpec:
        if self.bus is not None and self.buses:
            raise _located("expected either 'bus' or 'buses', found both", "buses")
        seen: set[str] = set()
        channels: dict[tuple[str, str], str] = {}
        for index, bus in enumerate(self.buses):
            if bus.name in seen:
                raise _located(f"duplicate bus name {bus.name!r}", "buses", index, "name")
            seen.add(bus.name)
            # One interface channel opened twice: each bus would receive every frame
            # of the other, so each device would see every reply twice.
            channel = (bus.interface, str(bus.channel))
            if channel in channels:
                raise _located(
                    f"expected each bus on its own channel, found bus {bus.name!r} on "
                    f"{bus.interface} channel {bus.channel!r} like bus {channels[channel]!r}",
                    "buses", index, "channel")
            channels[channel] = bus.name
        names = [b.name for b in self.bus_specs]
        for index, device in enumerate(self.devices):
            if device.bus is None and len(names) > 1:
                raise _located(f"missing 'bus': with several buses each device names one of {names}",
                               "devices", index)
            if device.bus is not None and device.bus not in names:
                raise _located(f"expected a bus of this configuration ({names}), found {device.bus!r}",
                               "devices", index, "bus")
        if self.simulate:
            for index, bus in enumerate(self.bus_specs):
                if bus.interface != "virtual":
                    raise _located(
                        f"simulate: true runs simulated devices on python-can's virtual bus; "
                        f"expected interface 'virtual', found {bus.interface!r}",
                        *(("buses", index) if self.buses else ("bus",)), "interface",
                    )
        return self

    @model_validator(mode="after")
    def _unique(self) -> SystemSpec:
        names: dict[str, int] = {}
        joints: dict[str, str] = {}
        for index, device in enumerate(self.devices):
            if device.name in names:
                raise _located(
                    f"duplicate device name {device.name!r}: also devices[{names[device.name]}]",
                    "devices", index, "name",
                )
            names[device.name] = index
            if device.joint_name in joints:
                raise _located(
                    f"joint {device.joint_name!r} is driven by both {joints[device.joint_name]!r} "
                    f"and {device.name!r}; expected one device per joint",
                    "devices", index, "joint",
                )
            joints[device.joint_name] = device.name
        for joint in self.controller:
            if joint not in joints:
                raise _located(
                    f"expected a joint of a device ({sorted(joints)}), found {joint!r}",
                    "controller", joint,
                )
        for index, device in enumerate(self.devices):
            if device.command_rate_hz is None:
                continue
            divider = self.loop.rate_hz / device.command_rate_hz
            if abs(divider - round(divider)) > 1e-9 or round(divider) < 1:
                raise _located(
                    f"expected a command rate that divides the loop rate {self.loop.rate_hz:g} Hz "
                    f"(e.g. {self.loop.rate_hz / max(1, round(divider)):.10g}), found "
                    f"{device.command_rate_hz:g} Hz",
                    "devices", index, "command_rate_hz",
                )
        return self


def _located(message: str, *loc: str | int) -> LocatedValueError:
    return LocatedValueError(message, loc)
