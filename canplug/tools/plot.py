"""Plots of a recorded run (``canplug plot LOG CONFIG --signals ... --out
FILE.png``): time series of state and command interfaces, with each device's
health shaded (stale yellow, lost red).

Needs matplotlib (the optional extra: ``pip install "canplug[plot]"``); it
draws with matplotlib's Agg backend through its object API (no display, no
global ``pyplot`` state).

Where the values come from:

- a **state interface** (``j1/position``, ``imu/linear_acceleration.x``): the replay's
  state after each ``read()`` (:class:`canplug.tools.replay.Replay`), i.e. the
  feedback decoded and converted by the device type as in the live run;
- a **command interface**, named ``PREFIX/command_NAME`` (``j1/command_position``
  is command interface ``j1/position``, as in the ``--json`` snapshot): the
  command frames the log says were sent, decoded by the engine's codec
  (:meth:`canplug.tools.wire_map.Decoded.command_values`). A frame holds the
  signals *after* the device type's ``convert_command``, clamped and
  quantized, in the interface's declared unit (its ``scale`` and ``offset``
  are data, so they are inverted exactly). When the device type does not
  override ``convert_command`` (the identity) these are the interface's
  values as sent. When it does, the conversion is probed
  (:func:`linear_command`): a linear map of the interface alone (a gear, rad
  -> turns) is inverted, so a command is drawn in its state's unit, rad,
  never turns; any other has no honest inverse, so the signal-level values
  are plotted and the legend says ``signal level``.

The figure: one panel per unit (a 24 V bus voltage never flattens the
joints' curves), each y label the quantities and their unit, time since the
log's first frame on the x axis (that instant, in UTC, in its label), the
legend beside the data, the devices and streams in the title.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from canplug.device import Device
from canplug.device_type import DeviceType
from canplug.errors import ConfigError
from canplug.freshness import Health
from canplug.snapshot import iso_utc
from canplug.tools.replay import Replay

__all__ = ["PLOT_EXTRA_HINT", "Series", "Collected", "require_matplotlib", "collect", "plot_log",
           "default_signals", "linear_command"]

PLOT_EXTRA_HINT = 'pip install "canplug[plot]"'

_BANDS = {Health.STALE: ("#f5d90a", "stale"), Health.LOST: ("#e5484d", "lost")}
_HATCHES = ("", "//", "\\\\", "xx", "..")


def require_matplotlib(what: str = "canplug plot") -> None:
    """Raise :class:`ImportError` naming ``what`` needs it and the extra to
    install when matplotlib cannot be imported."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise ImportError(f"{what} needs matplotlib, which is not installed: "
                          f"{PLOT_EXTRA_HINT}") from None


@dataclass
class Series:
    """One plotted signal: its name, label, device, the stream it comes
    from, its unit (``None``: not known), and points (seconds since the
    log's first frame, value)."""

    name: str
    label: str
    device: str
    kind: str  # "state" or "command"
    unit: str | None = None
    stream: str | None = None
    t: list[float] = field(default_factory=list)
    v: list[float] = field(default_factory=list)
    inverse: tuple[float, float] | None = None
    """For a command through a device type's ``convert_command``: the
    (scale, offset) it applies, so the frames' values are shown in the
    interface's unit (``(v - offset) / scale``)."""


@dataclass
class Collected:
    """What :func:`collect` gathered: the series, and per device its health
    intervals ``(start_s, end_s, health)`` for the shading; after
    :func:`plot_log`, the matplotlib ``figure`` drawn, and ``t0_s``, the
    log's first frame (Unix time)."""

    series: list[Series]
    bands: dict[str, list[tuple[float, float, Health]]]
    end_s: float
    figure: Any = None
    t0_s: float | None = None


def _identity_commands(device_type: DeviceType) -> bool:
    return type(device_type).convert_command is DeviceType.convert_command


def linear_command(device_type: DeviceType, local: str, locals_: Sequence[str]) -> tuple[float, float] | None:
    """The (scale, offset) a device type's ``convert_command`` applies to
    command interface ``local`` (signal = scale * interface + offset), found
    by probing it (its others at 0) and checked at further points and for
    leaving the others alone; ``None`` when it is not such a linear map of
    that interface alone (then there is no honest inverse)."""
    def signal_of(value: float) -> dict[str, float] | None:
        try:
            out = device_type.convert_command({name: (value if name == local else 0.0)
                                               for name in locals_})
            return {k: float(v) for k, v in out.items()}
        except Exception:  # a conversion that needs more than this: no inverse
            return None

    zero, one = signal_of(0.0), signal_of(1.0)
    if zero is None or one is None or local not in zero or local not in one:
        return None
    offset, scale = zero[local], one[local] - zero[local]
    if not (math.isfinite(scale) and math.isfinite(offset)) or scale == 0:
        return None
    for probe in (2.0, -3.7, 1e3):
        at = signal_of(probe)
        if at is None or not math.isclose(at[local], scale * probe + offset, rel_tol=1e-9,
                                          abs_tol=1e-12):
            return None
        if any(not math.isclose(at[k], zero[k], rel_tol=1e-9, abs_tol=1e-12)
               for k in at if k != local and k in zero):
            return None  # it moves other signals too: not one interface's own scale
    return scale, offset


def _resolve(replay: Replay, names: Sequence[str]) -> list[tuple[Series, Device, str]]:
    """Each requested name as (series, its device, its local interface); an
    old name of a renamed interface (``imu/orientation_x``) stands for the new."""
    system = replay.system
    states: dict[str, tuple[Device, str]] = {}
    commands: dict[str, tuple[Device, str]] = {}
    for device in system.devices:
        for local, spec in device.state_specs.items():
            states[device.interface_name(local, spec)] = (device, local)
        for local, cspec in device.command_specs.items():
            prefix = device.joint if cspec.scope == "joint" else device.name
            commands[f"{prefix}/command_{local}"] = (device, local)
    out: list[tuple[Series, Device, str]] = []
    for name in names:
        if name not in states and name not in commands:
            try:
                name = system.state_name(name)  # an old name: its new one, with a warning
            except KeyError:
                pass
        if name in states:
            device, local = states[name]
            stream = device.interface_streams.get(local)
            series = Series(name, name, device.name, "state", device.state_units.get(local),
                            None if stream is None else stream.name)
            out.append((series, device, local))
        elif name in commands:
            device, local = commands[name]
            command = next((c for c in device.command_messages if local in c.interfaces), None)
            series = Series(name, f"{name} (as sent)", device.name, "command",
                            device.command_units.get(local),
                            None if command is None else f"command {command.name}")
            if not _identity_commands(device.device_type):
                carried = list(command.interfaces) if command is not None else [local]
                series.inverse = linear_command(device.device_type, local, carried)
                if series.inverse is None:  # no honest inverse: the signal's own values
                    series.unit = None
                    series.label = (f"{name} (signal level: {device.device_type.name} converts "
                                    f"commands; not inverted)")
            out.append((series, device, local))
        else:
            raise ConfigError(
                f"--signals: expected a state interface ({', '.join(sorted(states))}) or a "
                f"command interface as PREFIX/command_NAME ({', '.join(sorted(commands))}), "
                f"found {name!r}")
    return out


def default_signals(replay: Replay) -> list[str]:
    """What ``canplug plot`` shows without ``--signals``: each joint's
    position, velocity and effort."""
    names = []
    for device in replay.system.devices:
        for local in ("position", "velocity", "effort"):
            spec = device.state_specs.get(local)
            if spec is not None and spec.scope == "joint":
                names.append(device.interface_name(local, spec))
    if not names:
        raise ConfigError("--signals: the configuration has no joint with a position, velocity "
                          "or effort; expected --signals NAME,...")
    return names


def collect(replay: Replay, names: Sequence[str] | None = None) -> Collected:
    """Run ``replay`` and gather the series ``names`` (default: the joints'
    position, velocity and effort) and the health bands of their devices."""
    wanted = _resolve(replay, default_signals(replay) if names is None else names)
    if not wanted:
        raise ConfigError("--signals: expected at least one interface name")
    states = [(s, d, local) for s, d, local in wanted if s.kind == "state"]
    commands: dict[tuple[str, str], list[Series]] = {}
    for series, device, local in wanted:
        if series.kind == "command":
            commands.setdefault((device.name, local), []).append(series)
    devices = {d.name: d for _, d, _ in wanted}
    health = {name: d.health_state for name, d in devices.items()}
    since = {name: 0.0 for name in devices}
    bands: dict[str, list[tuple[float, float, Health]]] = {name: [] for name in devices}
    end = 0.0
    for step in replay.steps():
        end = step.t_s
        for tr in step.transitions:
            if tr.device in devices:
                bands[tr.device].append((since[tr.device], tr.t_s, health[tr.device]))
                since[tr.device], health[tr.device] = tr.t_s, tr.after
        for series, device, local in states:
            value = device.state[local]
            series.t.append(step.t_s)
            series.v.append(value)
        if commands:
            for frame, decoded in step.sent:
                device_name = decoded.device
                if device_name is None or device_name not in devices:
                    continue
                values = decoded.command_values()
                for local, value in values.items():
                    for series in commands.get((device_name, local), ()):
                        series.t.append(frame.time_s - (replay.first_s or 0.0))
                        if series.inverse is not None:
                            scale, offset = series.inverse
                            value = (value - offset) / scale
                        series.v.append(value)
    for name in devices:
        bands[name].append((since[name], end, health[name]))
    return Collected([s for s, _, _ in wanted], {n: [b for b in bs if b[2] in _BANDS and b[1] > b[0]]
                                                 for n, bs in bands.items()}, end)


def _quantity(names: Sequence[str]) -> str:
    """What a panel's series measure, from their interfaces' local names
    (``position``; a command's as its state's)."""
    locals_ = [n.rpartition("/")[2].removeprefix("command_") for n in names]
    return ", ".join(dict.fromkeys(locals_))


def plot_log(log: str | Path, config: str | Path, device_types: Mapping[str, DeviceType],
             names: Sequence[str] | None, out: str | Path, *, rate_hz: float | None = None,
             title: str | None = None) -> Collected:
    """Replay ``log`` with ``config``, plot the interfaces ``names`` (default:
    each joint's position, velocity and effort) and write the figure to
    ``out`` (PNG, or any format matplotlib writes by the file's extension).

    One panel per unit (rad, rad/s, N·m, V, A, °C, ...; a command in its
    state's unit, never the drive's own), its y label the quantities and the
    unit; the time since the log's first frame on the x axis, that instant
    (UTC) in its label; each device's stale and lost stretches shaded; the
    legend beside the data, never over it; the devices and streams in the
    title. Returns what was plotted, with the figure."""
    require_matplotlib()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    with Replay(log, config, device_types, rate_hz=rate_hz) as replay:
        collected = collect(replay, names)
        collected.t0_s = replay.first_s
    units = list(dict.fromkeys(s.unit for s in collected.series))
    figure = Figure(figsize=(10.0, 1.2 + 2.3 * len(units)), dpi=100, layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(len(units), 1, sharex=True, squeeze=False)[:, 0]
    shaded_devices = [d for d, bands in collected.bands.items() if bands]
    for ax, unit in zip(axes, units):
        panel = [s for s in collected.series if s.unit == unit]
        for index, device in enumerate(shaded_devices):  # a hatch per device: which band is whose
            for band_start, band_end, health in collected.bands[device]:
                color, _ = _BANDS[health]
                ax.axvspan(band_start, band_end, facecolor=color, alpha=0.25, linewidth=0,
                           hatch=_HATCHES[index % len(_HATCHES)], edgecolor="#777777")
        for series in panel:
            label = f"{series.label} [{series.device}: {series.stream}]" if series.stream \
                else f"{series.label} [{series.device}]"
            if series.kind == "command":
                ax.step(series.t, series.v, where="post", linewidth=1.0, label=label)
            else:
                ax.plot(series.t, series.v, linewidth=1.2, label=label)
        handles, labels = ax.get_legend_handles_labels()
        for index, device in enumerate(shaded_devices):
            for health in (Health.STALE, Health.LOST):
                if any(h is health for _, _, h in collected.bands[device]):
                    color, word = _BANDS[health]
                    handles.append(Patch(facecolor=color, alpha=0.25, edgecolor="#777777",
                                         hatch=_HATCHES[index % len(_HATCHES)]))
                    labels.append(f"{device} {word}")
        # beside the axes: a legend inside would cover the curves
        ax.legend(handles, labels, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0,
                  fontsize="small", frameon=False)
        quantity = _quantity([s.name for s in panel])
        ax.set_ylabel(f"{quantity} ({unit})" if unit else f"{quantity} (signal level)"
                      if any(s.kind == "command" and s.unit is None for s in panel) else quantity)
        ax.grid(True, linewidth=0.3)
        ax.ticklabel_format(axis="y", useOffset=False)  # 30.0009 °C, not +3e1 and 0.0009
    origin = "" if collected.t0_s is None else f", t = 0 at {iso_utc(collected.t0_s)}"
    axes[-1].set_xlabel(f"time since the log's first frame (s{origin})")
    streams: dict[str, list[str]] = {}
    for series in collected.series:
        streams.setdefault(series.device, [])
        if series.stream and series.stream not in streams[series.device]:
            streams[series.device].append(series.stream)
    sources = "; ".join(f"{device} ({', '.join(found)})" if found else device
                        for device, found in streams.items())
    figure.suptitle(title or f"{Path(log).name} ({Path(config).name})\n{sources}",
                    fontsize="medium")
    try:
        figure.savefig(out)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"--out {out}: cannot write the plot: {exc}") from None
    collected.figure = figure
    return collected
