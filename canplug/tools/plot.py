"""Plots of a recorded run (``canplug plot LOG CONFIG --signals ... --out
FILE.png``): time series of state and command interfaces, with each device's
health shaded (stale yellow, lost red).

Needs matplotlib (the optional extra: ``pip install "canplug[plot]"``); it
draws with matplotlib's Agg backend through its object API (no display, no
global ``pyplot`` state).

Where the values come from:

- a **state interface** (``j1/position``, ``imu/accel_x``): the replay's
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
  values as sent; when it does, there is
  no inverse to apply honestly, so the signal-level values are plotted and
  the legend says ``signal level``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from canplug.device import Device
from canplug.device_type import DeviceType
from canplug.errors import ConfigError
from canplug.freshness import Health
from canplug.tools.replay import Replay

__all__ = ["PLOT_EXTRA_HINT", "Series", "require_matplotlib", "collect", "plot_log"]

PLOT_EXTRA_HINT = 'pip install "canplug[plot]"'

_BANDS = {Health.STALE: ("#f5d90a", "stale"), Health.LOST: ("#e5484d", "lost")}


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
    """One plotted signal: its name, label, device, and points (seconds
    since the log's first frame, value)."""

    name: str
    label: str
    device: str
    kind: str  # "state" or "command"
    t: list[float] = field(default_factory=list)
    v: list[float] = field(default_factory=list)


@dataclass
class Collected:
    """What :func:`collect` gathered: the series, and per device its health
    intervals ``(start_s, end_s, health)`` for the shading."""

    series: list[Series]
    bands: dict[str, list[tuple[float, float, Health]]]
    end_s: float


def _identity_commands(device_type: DeviceType) -> bool:
    return type(device_type).convert_command is DeviceType.convert_command


def _resolve(replay: Replay, names: Sequence[str]) -> list[tuple[Series, Device, str]]:
    """Each requested name as (series, its device, its local interface)."""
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
        if name in states:
            device, local = states[name]
            out.append((Series(name, name, device.name, "state"), device, local))
        elif name in commands:
            device, local = commands[name]
            exact = _identity_commands(device.device_type)
            label = f"{name} (as sent)" if exact else \
                f"{name} (signal level: {device.device_type.name} converts commands; not inverted)"
            out.append((Series(name, label, device.name, "command"), device, local))
        else:
            raise ConfigError(
                f"--signals: expected a state interface ({', '.join(sorted(states))}) or a "
                f"command interface as PREFIX/command_NAME ({', '.join(sorted(commands))}), "
                f"found {name!r}")
    return out


def collect(replay: Replay, names: Sequence[str]) -> Collected:
    """Run ``replay`` and gather the series ``names`` and the health bands of
    their devices."""
    wanted = _resolve(replay, names)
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
                        series.v.append(value)
    for name in devices:
        bands[name].append((since[name], end, health[name]))
    return Collected([s for s, _, _ in wanted], {n: [b for b in bs if b[2] in _BANDS and b[1] > b[0]]
                                                 for n, bs in bands.items()}, end)


def plot_log(log: str | Path, config: str | Path, device_types: Mapping[str, DeviceType],
             names: Sequence[str], out: str | Path, *, rate_hz: float | None = None,
             title: str | None = None) -> Collected:
    """Replay ``log`` with ``config``, plot the interfaces ``names`` (one
    panel per device, time in seconds since the log's first frame, health
    shaded) and write the figure to ``out`` (PNG, or any format matplotlib
    writes by the file's extension). Returns what was plotted."""
    require_matplotlib()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    with Replay(log, config, device_types, rate_hz=rate_hz) as replay:
        collected = collect(replay, names)
    panels = list(dict.fromkeys(s.device for s in collected.series))
    figure = Figure(figsize=(8.0, 1.0 + 2.2 * len(panels)), dpi=100, layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    for ax, device in zip(axes, panels):
        shaded: set[Health] = set()
        for start, end, health in collected.bands[device]:
            color, _ = _BANDS[health]
            ax.axvspan(start, end, color=color, alpha=0.3, linewidth=0)
            shaded.add(health)
        for series in (s for s in collected.series if s.device == device):
            if series.kind == "command":
                ax.step(series.t, series.v, where="post", linewidth=1.0, label=series.label)
            else:
                ax.plot(series.t, series.v, linewidth=1.2, label=series.label)
        handles, labels = ax.get_legend_handles_labels()
        for health in (Health.STALE, Health.LOST):
            if health in shaded:
                color, word = _BANDS[health]
                handles.append(Patch(color=color, alpha=0.3))
                labels.append(f"{device} {word}")
        ax.legend(handles, labels, loc="upper right", fontsize="small")
        ax.set_ylabel(device)
        ax.grid(True, linewidth=0.3)
    axes[-1].set_xlabel("time since the log's first frame (s)")
    figure.suptitle(title or f"{Path(log).name} ({Path(config).name})")
    try:
        figure.savefig(out)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"--out {out}: cannot write the plot: {exc}") from None
    return collected
