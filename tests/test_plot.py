"""``canplug plot``: a PNG of state and command interfaces from a recorded
run, health bands shaded (with matplotlib, the extra ``plot``); without
it, one error line naming the extra."""

from __future__ import annotations

import re
import sys
from collections.abc import Mapping
from pathlib import Path

import pytest

from canplug import DeviceType, FakeClock, Registry
from canplug.app import build_app
from canplug.cli import main
from canplug.errors import ConfigError
from canplug.freshness import Health
from canplug.recording import Recorder
from canplug.tools.replay import Replay

from conftest import EXAMPLES

SIGNALS = "j2/position,j2/command_position,j1/position,m2/temperature"


@pytest.fixture
def recorded(tmp_path: Path, channel: str, registry: Registry) -> tuple[Path, Path]:
    """examples/faults.yaml (m2 silent from 1 s to 2 s), 2.5 s under a FakeClock."""
    text = (EXAMPLES / "faults.yaml").read_text(encoding="utf-8")
    config = tmp_path / "faults.yaml"
    config.write_text(text.replace("canplug-faults", channel), encoding="utf-8")
    clock = FakeClock()
    app = build_app(config, registry, clock=clock)
    log = tmp_path / "faults.blf"
    recorder = Recorder(log, ["can0"], stamp=lambda: clock.now_ns() / 1e9)
    try:
        app.open()
        recorder.attach(app.system.buses.values())
        app.activate()
        app.loop.run(duration_s=2.5)
    finally:
        app.stop()
        recorder.close()
    return log, config


def test_plot_writes_a_png(recorded: tuple[Path, Path], tmp_path: Path, registry: Registry,
                           capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("matplotlib")
    from canplug.tools.plot import plot_log

    log, config = recorded
    out = tmp_path / "plot.png"
    assert main(["plot", str(log), str(config), "--signals", SIGNALS, "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert capsys.readouterr().out.startswith(f"wrote {out}: 4 series")
    collected = plot_log(log, config, registry.device_types, SIGNALS.split(","), tmp_path / "b.png")
    series = {s.name: s for s in collected.series}
    assert series["j2/command_position"].label == "j2/command_position (as sent)"
    assert series["j2/command_position"].kind == "command"
    assert len(series["j2/command_position"].t) == 1250  # one command per 2 ms cycle
    assert len(series["j2/position"].t) == len(series["j1/position"].t) == 1251  # per step
    bands = collected.bands["m2"]
    assert [h for _, _, h in bands] == [Health.LOST, Health.STALE, Health.LOST]  # start, 1 s, 1.3 s
    stale = next(b for b in bands if b[2] is Health.STALE)
    assert 1.0 < stale[0] < 1.03 and 1.2 < stale[1] < 1.35
    assert all(h is Health.LOST for _, _, h in collected.bands["m1"])  # until its first reply


def test_plot_without_matplotlib_names_the_extra(recorded: tuple[Path, Path], tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    log, config = recorded
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if not installed
    out = tmp_path / "plot.png"
    assert main(["plot", str(log), str(config), "--signals", SIGNALS, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ['error: canplug plot needs matplotlib, which is not installed: '
                   'pip install "canplug[plot]"']
    assert not out.exists()


def test_an_unknown_signal_is_one_line(recorded: tuple[Path, Path], tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("matplotlib")
    log, config = recorded
    assert main(["plot", str(log), str(config), "--signals", "j9/position", "--out",
                 str(tmp_path / "p.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--signals: expected a state interface" in err[0]
    assert "j1/command_position" in err[0] and "found 'j9/position'" in err[0]


def test_a_linear_conversion_is_inverted_any_other_is_plotted_at_signal_level(
        recorded: tuple[Path, Path], registry: Registry) -> None:
    """A plugin's convert_command that scales one interface (a gear, rad ->
    turns) is inverted: the command is drawn in its state's unit. One with
    no honest inverse is drawn as the signal's values, and the legend says so."""
    from canplug.tools.plot import collect

    class Geared(DeviceType):
        def convert_command(self, values: Mapping[str, float]) -> Mapping[str, float]:
            return {k: v * 2 + 0.5 if k == "position" else v for k, v in values.items()}

    class Cubed(DeviceType):
        def convert_command(self, values: Mapping[str, float]) -> Mapping[str, float]:
            return {k: v ** 3 if k == "position" else v for k, v in values.items()}

    log, config = recorded
    with Replay(log, config, registry.device_types) as replay:
        plain = collect(replay, ["j1/command_position"]).series[0]
    for kind, unit in ((Geared, "rad"), (Cubed, None)):
        types = dict(registry.device_types)
        types["cubemars_ak80_9"] = kind(registry.device_types["cubemars_ak80_9"].spec)
        with Replay(log, config, types) as replay:
            series = collect(replay, ["j1/command_position"]).series[0]
        assert series.unit == unit
        if kind is Geared:
            assert series.inverse == (2.0, 0.5) and series.label == "j1/command_position (as sent)"
        else:
            assert series.inverse is None
            assert series.label == ("j1/command_position (signal level: cubemars_ak80_9 converts "
                                    "commands; not inverted)")
    with Replay(log, config, types) as replay, pytest.raises(ConfigError, match="at least one"):
        collect(replay, [])
    assert plain.unit == "rad" and plain.inverse is None


def _axes(collected: object) -> list[object]:
    figure = collected.figure  # type: ignore[attr-defined]
    figure.canvas.draw()  # the layout done: the legends' and axes' places known
    return list(figure.axes)


def test_one_panel_per_unit_with_units_legends_beside_and_the_sources_in_the_title(
        recorded: tuple[Path, Path], tmp_path: Path, registry: Registry) -> None:
    """Read through matplotlib's own objects: every y label says its unit,
    the x label its time base, each legend is beside its axes (never over
    the curves), the title names the devices and their streams."""
    pytest.importorskip("matplotlib")
    from canplug.tools.plot import plot_log

    log, config = recorded
    out = tmp_path / "units.png"
    collected = plot_log(log, config, registry.device_types, SIGNALS.split(","), out)
    axes = _axes(collected)
    assert [ax.get_ylabel() for ax in axes] == ["position (rad)", "temperature (°C)"]  # type: ignore[attr-defined]
    assert re.fullmatch(r"time since the log's first frame \(s, t = 0 at "  # the instant, in UTC
                        r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{6}Z\)",
                        axes[-1].get_xlabel())  # type: ignore[attr-defined]
    position = axes[0]
    labels = [line.get_label() for line in position.get_lines()]  # type: ignore[attr-defined]
    assert labels == ["j2/position [m2: reply]", "j2/command_position (as sent) [m2: command mit]",
                      "j1/position [m1: reply]"]
    for ax in axes:
        legend = ax.get_legend()  # type: ignore[attr-defined]
        assert legend.get_window_extent().x0 >= ax.get_window_extent().x1  # type: ignore[attr-defined]
        texts = [t.get_text() for t in legend.get_texts()]
        assert "m2 stale" in texts and "m2 lost" in texts
    title = collected.figure._suptitle.get_text()  # type: ignore[attr-defined]
    assert "faults.blf (faults.yaml)" in title
    assert "m2 (reply, command mit)" in title and "m1 (reply)" in title
    # no signals given: each joint's position, velocity and effort, a panel each
    collected = plot_log(log, config, registry.device_types, None, tmp_path / "default.png")
    assert [s.name for s in collected.series] == [
        "j1/position", "j1/velocity", "j1/effort", "j2/position", "j2/velocity", "j2/effort"]
    assert [ax.get_ylabel() for ax in _axes(collected)] == [  # type: ignore[attr-defined]
        "position (rad)", "velocity (rad/s)", "effort (N·m)"]


def test_an_odrive_command_is_plotted_in_rad_beside_its_position(
        tmp_path: Path, channel: str, registry: Registry) -> None:
    """The ODrive's setpoints are turns on the wire (its interfaces' scale,
    2*pi); the plot shows them in rad, on the position's axis, where the
    position follows them."""
    pytest.importorskip("matplotlib")
    from canplug.tools.plot import plot_log

    text = (EXAMPLES / "odrive2.yaml").read_text(encoding="utf-8")
    config = tmp_path / "odrive2.yaml"
    config.write_text(text.replace("canplug-odrive", channel), encoding="utf-8")
    clock = FakeClock()
    app = build_app(config, registry, clock=clock)
    log = tmp_path / "odrive.blf"
    recorder = Recorder(log, ["odrive"], stamp=lambda: clock.now_ns() / 1e9)
    try:
        app.open()
        recorder.attach(app.system.buses.values())
        app.activate()
        app.loop.run(duration_s=2.0)
    finally:
        app.stop()
        recorder.close()
    collected = plot_log(log, config, registry.device_types,
                         ["hip/position", "hip/command_position", "axis0/bus_voltage"],
                         tmp_path / "odrive.png")
    series = {s.name: s for s in collected.series}
    command, position = series["hip/command_position"], series["hip/position"]
    assert command.unit == position.unit == "rad"
    assert command.inverse is None  # its turns are the interface's declared scale: data, applied
    assert max(abs(v) for v in command.v) > 0.9  # the sine's 1 rad, not its 0.16 turns
    assert max(abs(v) for v in command.v) == pytest.approx(max(abs(v) for v in position.v), abs=0.1)
    axes = _axes(collected)
    assert [ax.get_ylabel() for ax in axes] == ["position (rad)", "bus_voltage (V)"]  # type: ignore[attr-defined]
    assert len(axes[0].get_lines()) == 2  # type: ignore[attr-defined]
