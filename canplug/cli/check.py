"""``canplug check CONFIG``: every check ``run`` makes, without a bus."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from canplug.cli.output import EXIT_BAD_INPUT, EXIT_OK, error, escape, warn
from canplug.cli.signals import Signals

if TYPE_CHECKING:  # imported when a command runs: a signal during the imports ends quietly
    from canplug.budget import BusBudget
    from canplug.config import LoadedSystem
    from canplug.device import Device
    from canplug.plugins import Registry
    from canplug.ros2_spec import Ros2Config

__all__ = ["NAME", "configure", "run", "add_selection_options", "warn_budget", "print_budget", "codec_report", "print_codecs"]

NAME = "check"


def configure(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    """Add the ``check`` command to ``sub``."""
    parser = sub.add_parser("check", help="validate a configuration",
                            description="Validate a configuration: exit 0, or 2 with one error line.")
    parser.add_argument("config", type=Path)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--verbose", "-v", action="store_true",
                        help="also say, per device type, which DBC messages are not compiled "
                             "to generated code, and why")
    add_selection_options(parser)
    return parser


def add_selection_options(parser: argparse.ArgumentParser, *, ros2: bool = True) -> None:
    """``--bus NAME`` (and with ``ros2``, ``--ros2`` / ``--no-ros2``) on a
    command that reads a configuration (``run``, ``check``; ``sim``: ``--bus``)."""
    parser.add_argument("--bus", default=None, metavar="NAME",
                        help="only the bus NAME of the configuration and the devices on it "
                             "(one process per bus: the others run the other buses)")
    if ros2:
        parser.add_argument("--ros2", action=argparse.BooleanOptionalAction, default=None,
                            help="play the robot side of ros2_control's topic-based hardware "
                                 "interface over DDS instead of running the demo controller "
                                 "(on by default with a ros2: section; docs/ros2.md); needs "
                                 'pip install "canplug[ros2]"')


def run(args: argparse.Namespace, registry: Registry, signals: Signals) -> int:
    """Check ``args.config``; print what it holds and its bus budget (with
    ``--bus``, that bus's part; with ROS 2 on, what the bridge would publish
    and take: no DDS opened, none needed)."""
    from canplug.app import check_config, ros2_section
    from canplug.errors import ConfigError

    path: Path = args.config
    as_json: bool = args.json
    ros2: bool | None = getattr(args, "ros2", None)
    bus: str | None = getattr(args, "bus", None)
    try:
        loaded = check_config(path, registry, ros2=ros2, bus=bus)
    except ConfigError as exc:
        if as_json:
            print(json.dumps({"valid": False, "error": str(exc)}))
        error(str(exc))
        return EXIT_BAD_INPUT
    spec, system, budgets = loaded.spec, loaded.system, loaded.budgets
    ros = _ros2_summary(loaded, ros2_section(spec, ros2, bus))
    verbose: bool = getattr(args, "verbose", False)
    codecs = codec_report(system.devices) if verbose else []
    warn_budget(budgets)
    for warning in loaded.warnings:  # holds only in part, or has no effect: one line each
        warn(warning)
    if as_json:  # built only when asked: 10,000 devices' entries are not free
        summary: dict[str, Any] = {
            "valid": True,
            "file": str(path),
            "loop_rate_hz": spec.loop.rate_hz,
            "buses": [{"name": b.name, "interface": b.interface, "channel": b.channel,
                       "bitrate": b.bitrate, "fd": b.fd, "data_bitrate": b.data_bitrate}
                      for b in spec.bus_specs],
            "bus": {"name": spec.bus_specs[0].name, "interface": spec.bus_specs[0].interface,
                    "channel": spec.bus_specs[0].channel, "bitrate": spec.bus_specs[0].bitrate},
            "devices": [{"name": d.name, "type": d.device_type.name, "node_id": d.node_id,
                         "joint": d.joint} for d in system.devices],
            "simulate": spec.simulate,
            "budget": [b.as_dict() for b in budgets],
            "warnings": [*(w for b in budgets for w in b.warnings), *loaded.warnings],
            "ros2": ros,
        }
        if bus is not None:
            summary["other_joints"] = list(loaded.other_joints)
        if verbose:
            summary["codecs"] = codecs
        print(json.dumps(summary))
    else:
        buses = ", ".join(
            # the channel beside the name: a bus left unnamed is "can0" whatever its channel
            f"{b.name} ({b.interface} channel {b.channel!r}, {b.bitrate} bit/s"
            + (f", CAN FD{f' data {b.data_bitrate} bit/s' if b.data_bitrate else ''}" if b.fd else "")
            + ")" for b in spec.bus_specs)
        print(escape(f"{path}: valid: {len(system.devices)} device(s) on "
                      f"bus{'es' if len(spec.bus_specs) > 1 else ''} {buses}, loop {spec.loop.rate_hz:g} Hz"))
        if bus is not None:
            print(escape(f"--bus {bus}: the devices of bus {bus} alone; the joints of the other "
                         f"buses ({', '.join(loaded.other_joints) or 'none'}) are other processes'"))
        if ros is not None:
            print(escape(f"ros2: node {ros['node']} (domain {ros['domain']}), publishing "
                         f"{ros['joint_states_topic']} ({len(ros['joints'])} joints), "
                         f"{ros['dynamic_joint_states_topic']}, {ros['diagnostics_topic']}; taking "
                         f"{ros['joint_commands_topic']} for {', '.join(ros['commanded']) or 'none'}"))
        for budget in budgets:
            print_budget(budget)
        for entry in codecs:
            print_codecs(entry)
    return EXIT_OK


def _ros2_summary(loaded: LoadedSystem, config: Ros2Config | None) -> dict[str, Any] | None:
    """What the ROS 2 bridge of ``loaded`` would publish and take (its plan:
    no DDS), or ``None`` with ROS 2 off."""
    if config is None:
        return None
    from canplug.ros2.plan import build_plan

    plan = build_plan(loaded.system, config, other_joints=loaded.other_joints)
    namespace = "" if plan.namespace == "/" else plan.namespace
    return {"node": f"{namespace}/{plan.node}",
            "domain": config.domain_id if config.domain_id is not None else "ROS_DOMAIN_ID or 0",
            "joint_states_topic": plan.joint_states_topic,
            "joint_commands_topic": plan.joint_commands_topic,
            "dynamic_joint_states_topic": plan.dynamic_joint_states_topic,
            "diagnostics_topic": plan.diagnostics_topic,
            "joints": [j.name for j in plan.joints],
            "commanded": sorted(plan.commanded),
            "gains": {j.name: j.gains for j in plan.joints if j.gains}}


def codec_report(devices: list[Device]) -> list[dict[str, Any]]:
    """Per device type the devices use (in order): its DBC, how many messages
    it has, and each message not compiled to generated code, with why
    (``used``: whether the type uses it). A message that cannot be compiled
    at all (a DBC error) is listed with its error."""
    from canplug.codec import MessageCodec
    from canplug.dbc import load_dbc, message_flaw
    from canplug.errors import DbcError

    out: list[dict[str, Any]] = []
    seen: set[str] = set()
    for device in devices:
        device_type = device.device_type
        if device_type.name in seen:
            continue
        seen.add(device_type.name)
        spec = device_type.spec
        db = load_dbc(spec.dbc, encoding=spec.dbc_encoding)
        used = spec.messages_used()
        fallbacks: list[dict[str, Any]] = []
        for message in db.messages:
            flaw = message_flaw(message)
            if flaw is not None:
                fallbacks.append({"message": message.name, "used": message.name in used,
                                  "reason": f"left out: {flaw}"})
                continue
            try:
                reason = MessageCodec(message, {}).fallback_reason
                if reason is not None:
                    reason = (f"not compiled: {reason}; decoded and encoded signal by signal "
                              f"(not by cantools)")
            except DbcError as exc:
                reason = f"cannot be compiled: {exc.message}"
            if reason is not None:
                fallbacks.append({"message": message.name, "used": message.name in used,
                                  "reason": reason})
        out.append({"device_type": device_type.name, "dbc": str(spec.dbc),
                    "messages": len(db.messages), "not_compiled": fallbacks})
    return out


def print_codecs(entry: dict[str, Any]) -> None:
    """One device type's codec report: a line, then one line per message not compiled."""
    head = f"codecs of device type {entry['device_type']} ({entry['dbc']}): {entry['messages']} message(s), "
    fallbacks = entry["not_compiled"]
    if not fallbacks:
        print(escape(head + "all compiled to generated code (none coded signal by signal)"))
        return
    print(escape(head + f"{len(fallbacks)} not compiled to generated code:"))
    for item in fallbacks:
        print(escape(f"  {item['message']}{' (used)' if item['used'] else ''}: {item['reason']}"))


def warn_budget(budgets: list[BusBudget]) -> None:
    """Each bus budget's warnings, one line each."""
    for budget in budgets:
        for warning in budget.warnings:
            warn(warning)


def print_budget(budget: BusBudget) -> None:
    """One bus budget as a table (message names as wide as they come)."""
    print(f"bus budget {budget.bus} at {budget.loop_rate_hz:g} Hz:")
    width = max([14, *(len(f.message) for f in budget.flows)])
    device_width = max([16, *(len(f.device) for f in budget.flows)])
    print(f"  {'device':<{device_width}} {'dir':<3} {'message':<{width}} {'frames/s':>9} {'bits':>11} "
          f"{'kbit/s nom':>11} {'kbit/s worst':>12}")
    for flow in budget.flows:
        print(f"  {flow.device:<{device_width}} {flow.direction:<3} {flow.message:<{width}} "
              f"{flow.frames_per_s:>9,.0f} "
              f"{f'{flow.bits_nominal}-{flow.bits_worst}':>11} "
              f"{flow.frames_per_s * flow.bits_nominal / 1e3:>11,.1f} "
              f"{flow.frames_per_s * flow.bits_worst / 1e3:>12,.1f}")
    print(f"  total {budget.frames_per_s:,.0f} frames/s, {budget.bits_per_s_nominal / 1e3:,.1f} kbit/s "
          f"nominal ({budget.load_percent_nominal:.1f} %), {budget.bits_per_s_worst / 1e3:,.1f} kbit/s "
          f"worst case ({budget.load_percent_worst:.1f} %) of {budget.rate_text}")
    print(f"  per cycle: {budget.cycle_wire_time_us:.0f} µs of wire time (worst case) "
          f"in a {budget.period_us:.0f} µs period")
