"""``canplug plot``: a PNG of state and command interfaces from a recorded
run, health bands shaded (with matplotlib, the extra ``plot``); without
it, one error line naming the extra."""

from __future__ import annotations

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


def test_commands_a_plugin_converts_are_plotted_at_signal_level(
        recorded: tuple[Path, Path], registry: Registry) -> None:
    """No inverse of a plugin's convert_command to apply honestly: the legend says so."""
    from canplug.tools.plot import collect

    class Geared(DeviceType):
        def convert_command(self, values: Mapping[str, float]) -> Mapping[str, float]:
            return {k: v * 2 if k == "position" else v for k, v in values.items()}

    types = dict(registry.device_types)
    types["cubemars_ak80_9"] = Geared(registry.device_types["cubemars_ak80_9"].spec)
    log, config = recorded
    with Replay(log, config, types) as replay:
        collected = collect(replay, ["j1/command_position"])
    assert collected.series[0].label == ("j1/command_position (signal level: cubemars_ak80_9 "
                                         "converts commands; not inverted)")
    with Replay(log, config, types) as replay, pytest.raises(ConfigError, match="at least one"):
        collect(replay, [])
