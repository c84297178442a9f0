"""``canplug act CONFIG DEVICE ACTION``: send one of a device's named actions
(zero the encoder, clear errors, reboot) from the shell, and, when the action
declares a reply, wait for it and show what it says (set-zero's new offset,
a version), as the vendor tools do."""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from canplug.cli.output import EXIT_BAD_INPUT, EXIT_OK, EXIT_RUNTIME, error, escape
from canplug.cli.record import add_record_argument, close_recorder, open_recorder
from canplug.cli.signals import Signals
from canplug.cli.values import add_bus_override, bounded, bus_override

if TYPE_CHECKING:  # imported when a command runs: a signal during the imports ends quietly
    import can

    from canplug.app import App
    from canplug.device import Device
    from canplug.device_parts import Action
    from canplug.plugins import Registry

__all__ = ["NAME", "configure", "run"]

NAME = "act"

_timeout = bounded("milliseconds > 0 and at most 60000", lambda v: 0 < v <= 60_000)
_POLL_S = 0.0005  # how often the bus is drained while the reply is awaited


def configure(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    """Add the ``act`` command to ``sub``."""
    parser = sub.add_parser(
        "act", help="send one of a device's actions (e.g. clear_errors, set_zero) and show its reply",
        description="Open the configuration's buses, send DEVICE's action ACTION once, and close "
                    "them. No device is activated or deactivated: only that frame goes out. When "
                    "the action declares a reply (its device type's 'reply'), wait for it "
                    "(--timeout-ms) and show what it says: its decoded signals and the state "
                    "interfaces it sets (set-zero's new position, a version). Exit 0 when the bus "
                    "took it (and the reply came), 1 when it did not (or no reply came), 2 for an "
                    "unknown device or action (the known ones are listed).")
    parser.add_argument("config", type=Path)
    parser.add_argument("device")
    parser.add_argument("action")
    parser.add_argument("--timeout-ms", type=_timeout, default=500.0, metavar="MS",
                        help="how long to wait for the reply the action declares (default 500)")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON object: what was sent and the reply")
    add_bus_override(parser)
    add_record_argument(parser)
    return parser


def run(args: argparse.Namespace, registry: Registry, signals: Signals) -> int:
    """Send the action, await its reply; one line says what went out and what came back."""
    from canplug.config import load_config

    # the device's bus is the one --interface/--channel replace
    bus_name = _device_bus(load_config(args.config), args.device) if bus_override(args) else None
    from canplug.app import build_app

    app = build_app(args.config, registry, bus_override=bus_override(args, bus_name))
    recorder = None
    try:
        try:
            device = app.system.device(args.device)
            if args.action not in device.actions:
                device.action_frame(args.action)  # raises, naming the known actions
            action = device.actions[args.action]
        except KeyError as exc:
            error(f"{args.config}: {exc.args[0]}")
            return EXIT_BAD_INPUT
        recorder = open_recorder(args.record, [b.name for b in app.spec.bus_specs])
        signals.check()
        app.open()  # the buses open; no device is enabled
        if recorder is not None:
            recorder.attach(app.system.buses.values())
        reply = _Reply(app, device, action)
        started = time.monotonic()
        result = app.system.act(args.device, args.action)
        got = reply.wait(args.timeout_ms / 1e3) if result.sent and action.reply is not None else None
        after_ms = (time.monotonic() - started) * 1e3
        reply.close()
    finally:
        try:
            app.stop()  # never activated: nothing more goes out
        finally:
            close_recorder(recorder)
    route = action.route
    frame = action.frame()  # its own id: an action's id fields are its (a CyberGear's host id)
    payload = bytes(frame.data).hex()
    where = f"wire id 0x{frame.arbitration_id:X} ({route.codec.name}), payload {payload or '-'}"
    if not result.sent:
        error(f"{args.device}: {args.action} was not sent on {where}: "
              f"{app.system.buses[device.bus].last_error or 'the bus refused it'}")
        return EXIT_RUNTIME
    record: dict[str, Any] = {"unix_s": time.time(), "device": args.device, "action": args.action,
                              "sent": True, "wire_id": frame.arbitration_id,
                              "message": route.codec.name, "payload": payload, "reply": None}
    text = f"{args.device}: sent {args.action} on {where}"
    status = EXIT_OK
    if action.reply is not None:
        stream = action.reply
        if got is None:
            text += (f"; no reply on stream {stream.name} ({stream.route.codec.name}) within "
                     f"{args.timeout_ms:g} ms")
            status = EXIT_RUNTIME
        else:
            signals_, state = got
            record["reply"] = {"stream": stream.name, "message": stream.route.codec.name,
                               "after_ms": after_ms, "signals": _json_values(signals_),
                               "state": _json_values(state)}
            units = device.state_units
            shown = " ".join(f"{k}={_num(v)}" for k, v in signals_.items())
            interfaces = ", ".join(f"{k} {_num(v)}" + (f" {units[k]}" if units.get(k) else "")
                                   for k, v in state.items())
            text += (f"; reply (stream {stream.name}, {stream.route.codec.name}) after "
                     f"{after_ms:.1f} ms: "
                     f"{shown}" + (f"; so {interfaces}" if interfaces else ""))
    if args.json:
        print(json.dumps(record))
    else:
        print(escape(text))
    if status != EXIT_OK and not args.json:
        error(f"{args.device}: {args.action}: the reply it declares did not come")
    return status


def _device_bus(spec: Any, name: str) -> str | None:
    """The bus device ``name`` is on (``None`` if the configuration has no such device)."""
    for device in spec.devices:
        if device.name == name:
            return str(spec.bus_of(device))
    return None


def _num(value: float) -> str:
    return f"{value:.6g}" if math.isfinite(value) else str(value)


def _json_values(values: dict[str, float]) -> dict[str, float | None]:
    return {k: v if math.isfinite(v) else None for k, v in values.items()}


class _Reply:
    """The reply an action declares: its frames watched on the device's bus
    (a tap), the simulator pumped while waiting (a simulated configuration),
    the first frame of the reply stream decoded with the device's codec."""

    def __init__(self, app: App, device: Device, action: Action) -> None:
        from canplug.bus import route_key
        from canplug.recording import Stamped, add_tap

        self.app = app
        self.device = device
        self.stream = action.reply
        self.bus = app.system.buses[device.bus]
        self.frame: can.Message | None = None
        self._before = self.stream.rx if self.stream is not None else 0
        self._tap: Callable[..., None] | None = None
        if self.stream is not None:
            route = self.stream.route
            node_of = device.device_type.node_id_of

            def watch(msg: can.Message, sent: bool, wall: float | None = None,
                      mono: float | None = None, /) -> None:
                # the reply's id: its address bits (a reply's id may carry data: masked)
                key = route_key(msg.arbitration_id, msg.is_extended_id)
                if sent or self.frame is not None or key & route.key_mask != route.key \
                        or msg.is_remote_frame:
                    return
                if route.node_signal is not None and node_of(bytes(msg.data), route.codec,
                                                             route.node_signal) != device.node_id:
                    return  # a reply of another node on a shared id
                self.frame = msg

            self._tap = Stamped(watch)
            add_tap(self.bus, self._tap)

    def wait(self, timeout_s: float) -> tuple[dict[str, float], dict[str, float]] | None:
        """The reply's decoded signals and the state interfaces it set, or
        ``None`` when it did not come within ``timeout_s``."""
        stream = self.stream
        if stream is None:
            return None
        sim = self.app.sim
        deadline = time.monotonic() + timeout_s
        while stream.rx == self._before:
            if sim is not None:
                sim.pump()
            self.bus.poll_rx(1024, 5_000_000)
            if stream.rx != self._before:
                break
            if time.monotonic() >= deadline:
                return None
            time.sleep(_POLL_S)
        state = {local: self.device.state[local] for local in stream.signals}
        signals: dict[str, float] = {}
        if self.frame is not None:
            try:
                signals = dict(stream.route.decode(self.frame))  # id fields too
            except Exception:  # the device took it; its raw decode is only shown
                signals = {}
        return signals, state

    def close(self) -> None:
        """Take the tap off."""
        from canplug.recording import remove_tap

        if self._tap is not None:
            remove_tap(self.bus, self._tap)
            self._tap = None
