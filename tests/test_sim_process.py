"""The simulated devices in a process of their own (``canplug sim``), and
the own-frame echoes of python-can's udp_multicast."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from canplug import CanSystem, load_config_text
from canplug.cli import main
from canplug.own_echoes import DropOwnEchoes
from canplug.plugins import Registry

# interface-local IPv6 multicast: delivered on this machine only, never on a network
GROUP = "ff11:7079:7468:6f6e:6465:6d6f:6d63:6173"


def test_the_simulator_package_does_not_import_the_host_engine() -> None:
    code = ("import sys, canplug.sim, canplug.sim.wire, canplug.sim.generic; "
            "print(sorted(m for m in sys.modules if m in ('canplug.system', 'canplug.executor', "
            "'canplug.loop')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_canplug_sim_refuses_an_in_process_bus(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "config.yaml"
    config.write_text("bus: {interface: virtual, channel: x}\n"
                      "devices:\n  - {name: m1, type: cubemars_ak80_9, node_id: 1}\n",
                      encoding="utf-8")
    assert main(["sim", str(config)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {config}:1: bus.interface: canplug sim "
                                               "serves another process")


class _Loopback(can.BusABC):
    """A bus that hears its own frames, like udp_multicast, plus what ``inject`` adds."""

    def __init__(self) -> None:
        self.queue: list[can.Message] = []
        super().__init__(channel="loop")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.queue.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self.queue.pop(0) if self.queue else None), False


def _frame(i: int, data: bytes = b"\x01") -> can.Message:
    return can.Message(arbitration_id=i, is_extended_id=False, data=data)


def test_own_echoes_are_dropped_and_a_drain_goes_on_past_them() -> None:
    inner = _Loopback()
    bus = DropOwnEchoes(inner)
    try:
        bus.send(_frame(0x10))
        inner.queue.append(_frame(0x20))  # another node's frame, after our echo
        bus.send(_frame(0x30))
        got = [bus._recv_internal(0.0)[0] for _ in range(3)]
        assert [m.arbitration_id if m else None for m in got] == [0x20, None, None]
        assert bus.echoes_dropped == 2
        # another node's identical frame after our echo was taken is traffic
        inner.queue.append(_frame(0x10))
        msg = bus._recv_internal(0.0)[0]
        assert msg is not None and msg.arbitration_id == 0x10
    finally:
        bus.shutdown()


def test_a_lost_echo_does_not_make_the_later_ones_traffic() -> None:
    inner = _Loopback()
    bus = DropOwnEchoes(inner)
    try:
        bus.send(_frame(0x10))
        inner.queue.clear()  # its echo lost
        bus.send(_frame(0x11))
        assert bus._recv_internal(0.0)[0] is None and bus.echoes_dropped == 1
    finally:
        bus.shutdown()


def _multicast_or_skip(port: int) -> None:
    pytest.importorskip("msgpack", reason="udp_multicast needs the 'udp' extra (msgpack)")
    try:
        bus = can.Bus(interface="udp_multicast", channel=GROUP, port=port)
    except (can.CanError, OSError) as exc:
        pytest.skip(f"no IPv6 multicast here: {exc}")
    bus.shutdown()


def _udp_config(port: int) -> str:
    return (f"bus: {{name: arm, interface: udp_multicast, channel: '{GROUP}', "
            f"options: {{port: {port}}}}}\n"
            "loop: {rate_hz: 200}\n"
            "devices:\n"
            "  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1}\n"
            "  - {name: m2, type: cubemars_ak80_9, node_id: 2, joint: j2}\n")


def test_canplug_sim_answers_a_host_in_another_process(tmp_path: Path, registry: Registry) -> None:
    """``canplug sim`` serves the devices over udp_multicast; a host in this
    process gets their replies, and its own frames' echoes are not counted as
    unknown traffic. Asserted: that replies came, not how fast."""
    port = random.randint(20000, 40000)
    _multicast_or_skip(port)
    config = tmp_path / "config.yaml"
    config.write_text(_udp_config(port), encoding="utf-8")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    sim = subprocess.Popen([sys.executable, "-m", "canplug", "sim", str(config), "--json",
                            "--status-interval", "0.2", "--duration", "60",
                            "--record", str(tmp_path / "sim.log")],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert sim.stdout is not None
        ready = json.loads(sim.stdout.readline())  # blocks until the devices listen
        assert ready["ready"] is True and ready["devices"] == 2
        assert abs(ready["unix_s"] - time.time()) < 60  # wall-clock time, as snapshots carry it
        system = CanSystem(load_config_text(_udp_config(port)), registry.device_types)
        system.configure()
        try:
            system.activate()
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and min(d.rx for d in system.devices) < 20:
                system.read()
                for joint in ("j1", "j2"):
                    system.set_command(f"{joint}/position", 0.0)
                    system.set_command(f"{joint}/kp", 1.0)
                    system.set_command(f"{joint}/kd", 0.1)
                system.write()
                time.sleep(0.005)
            counters = system.buses["arm"].counters
            assert min(d.rx for d in system.devices) >= 20
            assert counters.unknown_id == 0 and counters.malformed == 0
            assert counters.decoded + counters.coalesced == counters.rx
        finally:
            system.shutdown()
    finally:
        sim.send_signal(signal.SIGTERM)
        out, err = sim.communicate(timeout=30)
    assert sim.returncode == 128 + signal.SIGTERM, err
    final = json.loads(out.strip().splitlines()[-1])
    assert final["final"] is True and final["buses"]["arm"]["frames_sent"] >= 40
    assert err == ""
    # --record, the simulator's side: what it sent (tx) and took in (rx), read by python-can
    with can.LogReader(tmp_path / "sim.log") as reader:
        frames = list(reader)
    assert sum(not m.is_rx for m in frames) == final["buses"]["arm"]["frames_sent"]
    assert any(m.is_rx for m in frames)
