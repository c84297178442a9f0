"""What a configuration valid field by field can still never do as a whole.

``canplug check`` promises that a configuration it accepts can reach ``ok``
on the bus it describes (docs/reliability.md). The field-by-field checks
(:mod:`canplug.config_model`), the device build, the wire ids and the bus
budget cannot see everything that breaks that promise; this module looks at
the built system as a whole:

- **bus options against the devices**: python-can ``can_filters`` that drop
  every frame of a feedback stream a device's health counts on;
- **timing** (see :mod:`canplug.timing_checks`): timeouts against the loop
  period and the gaps between frames, inter-frame delays against the
  period, the watchdog against the period;
- **entries that do nothing**: a key with no effect on what runs (a
  ``controller`` entry for a device that takes no commands, a policy key no
  stream of the device uses, ``rx`` keys of the other receive mode, ...).

Each finding is refused (it can never hold: one located line with the
numbers and the way out) or a warning (a user may mean it), with the key path
it is about; :func:`canplug.config.load_system` locates and reports them.
"""

from __future__ import annotations

from dataclasses import dataclass

from canplug.bus_open import filters_pass, filters_pass_every
from canplug.config_model import SystemSpec
from canplug.demo_controller import DemoController
from canplug.device import Device
from canplug.system import CanSystem
from canplug.timing_checks import frames_per_cycle, timing_findings

__all__ = ["Finding", "check_system"]


@dataclass(frozen=True)
class Finding:
    """One whole-configuration problem: refused or a warning, at a key path."""

    key_path: str
    message: str
    refused: bool


def check_system(system: CanSystem, *, rate_hz: float | None = None) -> list[Finding]:
    """Every whole-configuration finding of ``system`` (its loop at ``rate_hz``
    when given, as ``canplug run --rate`` runs it), the refusals first."""
    timing = [Finding(f.key_path, f.message, f.refused)
              for f in timing_findings(system, rate_hz=rate_hz)]
    findings = [*_filter_findings(system), *timing, *_no_effect_findings(system)]
    return sorted(findings, key=lambda f: not f.refused)


def _bus_key(spec: SystemSpec, name: str) -> str:
    if spec.buses:
        return f"buses[{[b.name for b in spec.buses].index(name)}]"
    return "bus"


def _filter_findings(system: CanSystem) -> list[Finding]:
    """``can_filters`` against every feedback id: a stream whose frames no
    filter lets through is never fresh; when the device's health counts on
    it, the device is never ``ok`` (refused), else it is only silent (a
    warning). The filters' shape is checked before (:mod:`canplug.bus_open`)."""
    out: list[Finding] = []
    spec = system.spec
    on_bus: dict[str, list[Device]] = {}
    for device in system.devices:
        on_bus.setdefault(device.bus, []).append(device)
    for bus in spec.bus_specs:
        filters = bus.options.get("can_filters")
        if not filters:
            continue
        where = f"{_bus_key(spec, bus.name)}.options.can_filters"
        for device in on_bus.get(bus.name, ()):
            for stream in device.streams:
                route = stream.route
                if route.free_mask:  # data in its id: every value of it must pass
                    if filters_pass_every(filters, route.wire_id, route.extended, route.free_mask):
                        continue
                elif filters_pass(filters, route.wire_id, route.extended):
                    continue
                mask = (0x1FFF_FFFF if route.extended else 0x7FF) & ~route.free_mask
                add = (f"{{can_id: 0x{route.wire_id:X}, can_mask: 0x{mask:X}"
                       f"{', extended: true' if route.extended else ''}}}")
                data = (f" (whatever its data bits 0x{route.free_mask:X})" if route.free_mask
                        else "")
                text = (f"no filter lets wire id 0x{route.wire_id:X}{data} through, the "
                        f"{stream.kind} stream {stream.name!r} ({route.codec.name}) of device "
                        f"{device.name!r}")
                if stream.counts_for_health:
                    out.append(Finding(where, f"{text}: the device would never be ok; expected "
                                              f"filters that pass every feedback id (add {add})",
                                       refused=True))
                else:
                    out.append(Finding(where, f"{text} (not counted in its health): its values "
                                              f"never arrive; add {add} to read them", refused=False))
    return out


def _no_effect_findings(system: CanSystem) -> list[Finding]:
    """Every key that can have no effect on what runs: refused where the entry
    can only be a mistake (a command rate for a device that takes no
    commands), warned where it does nothing in this configuration (a
    ``controller`` entry for a joint the demo controller cannot drive, in its
    own words, and the rest below), as an unknown key is one line today.
    Only keys the file gives are judged."""
    spec = system.spec
    out: list[Finding] = []
    by_joint = {d.joint: (i, d) for i, d in enumerate(system.devices)}
    commands = set(system.command_interface_names)
    # what the demo controller cannot drive, or a required interface nothing sets: its words
    for line in DemoController(system, spec.controller).advice():
        key, _, text = line.partition(": ")
        out.append(Finding(key, text, refused=False))
    for joint, trajectory in spec.controller.items():
        index, device = by_joint[joint]
        kind = device.device_type.name
        given = trajectory.model_fields_set
        idle = sorted(k for k in ("amplitude", "frequency_hz", "phase_deg") if k in given)
        if trajectory.kind == "hold" and idle:
            out.append(Finding(f"controller.{joint}.{idle[0]}", (
                f"{', '.join(idle)} of a 'hold' trajectory have no effect (it holds offset); "
                f"expected kind: sine to use them"), refused=False))
        # the gains: sent with a position command that has them, used by the PD law of an
        # effort joint, and of no use to a velocity joint
        if f"{joint}/position" in commands:
            unused = [g for g in ("kp", "kd") if g in given and f"{joint}/{g}" not in commands]
            why = "it has no command interface {joint}/{gain}: this gain is never sent"
        elif f"{joint}/velocity" in commands:
            unused = [g for g in ("kp", "kd") if g in given]
            why = "the demo controller drives its velocity: {gain} is never used"
        else:
            unused = []
            why = ""
        for gain in unused:
            out.append(Finding(f"controller.{joint}.{gain}", (
                f"device {device.name!r} ({kind}): " + why.format(joint=joint, gain=gain)),
                refused=False))
    for index, (dev_spec, device) in enumerate(zip(spec.devices, system.devices, strict=True)):
        where = f"devices[{index}]"
        kind = device.device_type.name
        if dev_spec.command_rate_hz is not None and not device.command_messages:
            out.append(Finding(f"{where}.command_rate_hz", (
                f"device {device.name!r} ({kind}) takes no commands: a command rate can have no "
                f"effect; expected no command_rate_hz"), refused=True))
        out.extend(_policy_findings(where, dev_spec.policy.model_fields_set, device))
        scopes = [s.scope for s in device.state_specs.values()]
        scopes += [c.scope for c in device.command_specs.values()]
        if dev_spec.joint is not None and "joint" not in scopes \
                and dev_spec.joint not in spec.controller:  # else the controller's words say it
            out.append(Finding(f"{where}.joint", (
                f"device {device.name!r} ({kind}) has no joint interface (its interfaces are "
                f"{device.name}/...): the joint name has no effect"), refused=False))
    rx = spec.rx
    given_rx = rx.model_fields_set
    other = (("switch_interval_us",) if rx.mode == "poll"
             else ("max_frames_per_read", "time_budget_us", "coalesce"))
    for key in other:
        if key in given_rx:
            out.append(Finding(f"rx.{key}", (
                f"rx.{key} has no effect with rx.mode {rx.mode} (it is for "
                f"{'thread' if rx.mode == 'poll' else 'poll'})"), refused=False))
    timing = spec.timing
    if timing.spin_us is not None:
        for key in ("spin_quantile", "spin_max_us", "cycle_spin_quantile", "cycle_spin_max_us"):
            if key in timing.model_fields_set:
                out.append(Finding(f"timing.{key}", (
                    f"timing.{key} has no effect: spin_us ({timing.spin_us:g}) fixes both spin "
                    f"thresholds"), refused=False))
    per_cycle = frames_per_cycle(system)
    used = {d.bus for d in system.devices}  # a set: not a scan of every device per bus
    for index, bus in enumerate(spec.bus_specs):
        where = f"buses[{index}]" if spec.buses else "bus"
        if bus.name not in used:
            out.append(Finding(where, f"bus {bus.name!r} has no device: it is opened and read for "
                                      f"nothing", refused=False))
        cap = bus.max_frames_per_cycle
        most = per_cycle.get(bus.name, 0)
        if cap is not None and cap >= most:
            out.append(Finding(f"{where}.max_frames_per_cycle", (
                f"bus {bus.name!r} sends at most {most} command frame(s) a cycle, within "
                f"max_frames_per_cycle {cap}: the budget is never reached, so it has no effect"),
                refused=False))
    return out


def _policy_findings(where: str, given: set[str], device: Device) -> list[Finding]:
    """Policy keys the file gives that none of the device's streams use."""
    out: list[Finding] = []
    kinds = {s.kind for s in device.streams}
    stale_users = [s for s in device.streams if s.kind == "reply"
                   and device.device_type.spec.feedback[s.name].stale_timeout_ms is None]
    stale_users += [s for s in device.streams if s.kind == "broadcast" and s.period_ns is None
                    and device.device_type.spec.feedback[s.name].stale_timeout_ms is None]
    uses = {
        "stale_timeout_ms": bool(stale_users),
        "max_missed": bool(kinds & {"reply", "query"}),
        "recover_after": bool(kinds & {"reply", "broadcast"}),
        "on_stale": bool(device.command_messages) or device.on_stale == "error",
    }
    why = {
        "stale_timeout_ms": "each of its streams has a stale timeout of its own (a broadcast's "
                            "from its period)",
        "max_missed": "it has no reply or query stream to miss",
        "recover_after": "its only streams are queries, which recover on one answer",
        "on_stale": "it takes no commands (only 'error' would act)",
    }
    for key, used in uses.items():
        if key in given and not used:
            out.append(Finding(f"{where}.policy.{key}", (
                f"policy.{key} has no effect on device {device.name!r} "
                f"({device.device_type.name}): {why[key]}"), refused=False))
    return out
