"""Frames that never left: who is told, and what it changes.

A frame skipped past its plan's deadline, superseded by the next plan,
cancelled, or refused by the bus is not counted as sent by its device
(``unsent``), owes no reply, and leaves the device able to send what it
must send again (enable frames on recovery, enable frames after the
watchdog). Deactivation drops what a scheduled plan still held.
Under a FakeClock, against python-can's virtual bus.
"""

from __future__ import annotations

import can

from canplug import CanSystem, ControlLoop, FakeClock, Registry, load_config_text
from canplug.freshness import Health

from conftest import arm_yaml, drain

EXIT_MOTOR_MODE = bytes.fromhex("FFFFFFFFFFFFFFFD")


def _active(registry: Registry, channel: str, clock: FakeClock, extra: str = "", count: int = 4,
            bus_extra: str = "") -> CanSystem:
    text = arm_yaml(channel, count, extra=extra).replace("simulate: true\n", "")
    if bus_extra:
        text = text.replace("bitrate: 1000000}", f"bitrate: 1000000, {bus_extra}}}")
    system = CanSystem(load_config_text(text), registry.device_types, clock=clock,
                       watchdog_thread=False)
    system.configure()
    system.activate()
    for device in system.devices:
        system.set_command(f"{device.joint}/position", 0.0)
    return system


def test_deactivate_drops_the_scheduled_plan_before_the_exit_frames(
        registry: Registry, channel: str, clock: FakeClock, listener_bus: can.BusABC) -> None:
    system = _active(registry, channel, clock, "tx: {mode: scheduled, inter_frame_delay_us: 100}\n")
    try:
        drain(listener_bus)  # activation
        clock.advance(1e-3)
        system.write(0.0, 0.001)  # m1's command goes now, m2..m4 are scheduled
        system.deactivate()  # 4 exit frames, 100 µs apart: still within the plan's deadline
        system.release_tx()  # nothing of the old plan is left to release
        frames = drain(listener_bus)
        assert [m.arbitration_id for m in frames] == [1, 1, 2, 3, 4]
        assert all(bytes(m.data) == EXIT_MOTOR_MODE for m in frames[1:])
        devices = system.snapshot()["devices"]
        assert [devices[f"m{i}"]["unsent"] for i in range(1, 5)] == [0, 1, 1, 1]
    finally:
        system.shutdown()


def test_a_command_the_bus_refuses_owes_no_reply(
        registry: Registry, channel: str, clock: FakeClock) -> None:
    # sends fail from 0.5 s on (the bus's "transmit buffer full"); blocking mode
    system = _active(registry, channel, clock, bus_extra="inject: {send_errors: [[0.5, 100]]}", count=1)
    try:
        clock.advance(0.6)
        for _ in range(5):
            system.read()
            system.write()
            clock.advance(0.001)
        m1 = system.snapshot()["devices"]["m1"]
        assert (m1["tx"], m1["unsent"], m1["missed"]) == (0, 5, 0)
    finally:
        system.shutdown()


def test_enable_frames_after_the_watchdog_are_sent_again_if_refused(
        registry: Registry, channel: str, clock: FakeClock, listener_bus: can.BusABC) -> None:
    system = _active(registry, channel, clock, bus_extra="inject: {send_errors: [[0.5, 0.6]]}", count=1)
    try:
        system.watchdog.tripped = True  # as if the watchdog had sent the safe frames
        clock.advance(0.55)
        drain(listener_bus)
        system.write()  # enable + command, both refused
        assert not system.watchdog_tripped  # handed to the devices:
        assert system.device("m1").reenable_pending  # the enable frames are due again
        clock.advance(0.1)
        system.write()
        sent = drain(listener_bus)
        assert [bytes(m.data) for m in sent][0] == bytes.fromhex("FFFFFFFFFFFFFFFC")  # enter motor mode
        assert not system.device("m1").reenable_pending
    finally:
        system.shutdown()


def test_a_lost_enable_frame_of_a_recovering_device_is_sent_again(
        registry: Registry, channel: str, clock: FakeClock) -> None:
    system = _active(registry, channel, clock, "", count=1)
    try:
        device = system.device("m1")
        device.on_stale = "disable"
        device.health_state = Health.STALE
        assert bytes(device.frames_for_cycle()[0].data) == EXIT_MOTOR_MODE  # disabled
        device.health_state = Health.OK
        enable, command = device.frames_for_cycle()
        device.withdraw_frame(enable)  # e.g. superseded before it went
        reply = device.stream_named("reply")
        before = len(reply.pending)  # what the earlier cycles still owe
        again = device.frames_for_cycle()
        assert [bytes(m.data) for m in again[:-1]] == [bytes(enable.data)]
        assert len(reply.pending) == before + 2
        device.withdraw_frame(again[-1])
        # the command never left, but enter-motor-mode did, and the firmware answers it
        assert len(reply.pending) == before + 1
        device.withdraw_frame(again[0])
        assert len(reply.pending) == before  # neither left: this cycle owes no reply
    finally:
        system.shutdown()


def test_the_loop_bounds_plans_by_its_next_cycle(
        registry: Registry, channel: str, clock: FakeClock) -> None:
    # 5 devices 250 µs apart: the plan does not fit in 1 ms. The loop gives
    # write() its next cycle as the deadline, so the frames that cannot start
    # before it are skipped as overlong at once, never left to be superseded.
    system = _active(registry, channel, clock, "tx: {mode: scheduled, inter_frame_delay_us: 250}\n",
                     count=5)
    try:
        ControlLoop(system, 1000).run(cycles=6)
        executor = system.executors["can0"]
        assert executor.plans_overlong == 6
        assert executor.frames_superseded == 0
        devices = system.snapshot()["devices"]
        assert sum(d["unsent"] for d in devices.values()) == executor.frames_skipped > 0
        assert all(d["tx"] + d["unsent"] == 6 for d in devices.values())
    finally:
        system.shutdown()


def test_a_slow_cycle_still_sends_its_commands_in_blocking_mode(
        registry: Registry, channel: str, clock: FakeClock, listener_bus: can.BusABC) -> None:
    system = _active(registry, channel, clock, count=4)
    try:
        drain(listener_bus)  # activation
        cycles = []

        def slow_controller(t: float, period: float) -> None:
            cycles.append(t)
            if len(cycles) == 2:
                clock.advance(1.5e-3)  # this cycle's controller overruns the period

        ControlLoop(system, 1000, slow_controller).run(cycles=3)
        sent = [m.arbitration_id for m in drain(listener_bus)]
        assert sent == [1, 2, 3, 4] * 3
        assert system.executors["can0"].frames_skipped == 0
    finally:
        system.shutdown()
