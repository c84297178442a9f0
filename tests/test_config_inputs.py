"""Inputs that used to hang, crash or pass silently (issue 10, the loading
part; issue 14 item 7): YAML alias bombs and deep nesting, control characters,
non-regular and oversized files, duplicate keys spelled differently, numbers
beyond their physical bounds, names that break ``<joint>/<interface>``, DBC
encodings and duplicate frame ids, and errors that quote hostile bytes.

Each test fails on the code before the fix, by a wrong or missing error, a
RecursionError, or (for what used to hang) the time limit of
:func:`within_seconds`.
"""

from __future__ import annotations

import logging
import os
import resource
import signal
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import FrameType

import pytest
import yaml

import canplug.config as config_module
from canplug import ConfigError, DbcError, Registry, load_config, load_config_text, load_dbc
from canplug.config import MAX_ALIAS_NODES, MAX_YAML_DEPTH, load_device_type_file, load_system
from canplug.config_model import SIM_MAX_KD, SIM_MAX_KP, SIM_STEP_S, sim_min_inertia
from canplug.errors import printable
from canplug.config_files import MAX_FILE_BYTES, UnreadableFile, read_regular_file

from conftest import arm_yaml

FILE = "robot.yaml"
HEAD = ("bus: {interface: virtual, channel: canplug-inputs}\n"
        "devices:\n  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1}\n")


MEMORY_CAP_BYTES = 2 * 1024**3


def _vm_bytes() -> int:
    with open("/proc/self/status", encoding="ascii") as status:
        for line in status:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0


@contextmanager
def within_seconds(seconds: float) -> Iterator[None]:
    """Fail instead of hanging or eating the machine: what used to block
    forever (a FIFO), walk an alias bomb for minutes or read ``/dev/zero``
    without end must end well within ``seconds`` (TimeoutError) and 2 GiB more
    address space (MemoryError)."""

    def expire(signum: int, frame: FrameType | None) -> None:
        raise TimeoutError(f"still running after {seconds} s")

    previous = signal.signal(signal.SIGALRM, expire)
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    cap = _vm_bytes() + MEMORY_CAP_BYTES
    if hard == resource.RLIM_INFINITY or cap < hard:
        resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def config_error(text: str) -> ConfigError:
    with within_seconds(10), pytest.raises(ConfigError) as info:
        load_config_text(text, file=FILE)
    return info.value


@pytest.fixture(params=["libyaml", "python"])
def parser(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Run a test through the fast path (libyaml composes) and through the
    pure-Python bounded composer (the fallback, and the reference)."""
    if request.param == "python":
        monkeypatch.setattr(config_module, "_FAST_LOADER", None)
    elif config_module._FAST_LOADER is None:
        pytest.skip("PyYAML without libyaml")
    return str(request.param)


def one_line(err: ConfigError) -> str:
    text = str(err)
    assert "\n" not in text and text.isprintable(), repr(text)
    return text


# ---- YAML: aliases and nesting -------------------------------------------------


def billion_laughs(levels: int = 9) -> str:
    text = HEAD + "x0: &x0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]\n"
    for i in range(1, levels + 1):
        text += f"x{i}: &x{i} [" + ", ".join([f"*x{i - 1}"] * 9) + "]\n"
    return text


def test_billion_laughs_is_refused_at_the_alias_that_crosses_the_bound(parser: str) -> None:
    text = billion_laughs()
    assert len(text) < 1024
    err = config_error(text)
    # 9**5 + ... > 100,000 nodes: the alias that crosses the bound is on x5's line
    assert err.line == 9, one_line(err)
    assert f"expected aliases to add at most {MAX_ALIAS_NODES} nodes" in err.message
    assert "alias *x4" in err.message


def test_aliases_within_the_bound_load(parser: str, channel: str) -> None:
    text = (f"bus: {{interface: virtual, channel: {channel}}}\n"
            "devices:\n"
            "  - {name: m1, type: cubemars_ak80_9, node_id: 1, policy: &fast {stale_timeout_ms: 10}}\n"
            "  - {name: m2, type: cubemars_ak80_9, node_id: 2, policy: *fast}\n"
            "  - &m3 {name: m3, type: cubemars_ak80_9, node_id: 3}\n"
            "  - {<<: *m3, name: m4, node_id: 4}\n")
    spec = load_config_text(text, file=FILE)
    assert [d.policy.stale_timeout_ms for d in spec.devices] == [10, 10, None, None]
    assert [(d.name, d.node_id) for d in spec.devices] == [("m1", 1), ("m2", 2), ("m3", 3), ("m4", 4)]


@pytest.mark.parametrize("text, line", [
    (HEAD + "x: &a [1, *a]\n", 4),
    (HEAD + "x: &a {self: *a}\n", 4),
    (HEAD + "controller: &c\n  j1: {kind: hold}\n  again: *c\n", 6),
    ("devices: &d [{name: m1, type: cubemars_ak80_9, node_id: 1}, *d]\n", 1),
])
def test_recursive_alias_is_refused(parser: str, text: str, line: int) -> None:
    err = config_error(text)
    assert err.line == line, one_line(err)
    assert "recursive alias" in err.message


@pytest.mark.parametrize("text, line", [
    (HEAD + "x: " + "[" * 5000 + "]" * 5000 + "\n", 4),
    (HEAD + "x: " + "{a: " * 5000 + "1" + "}" * 5000 + "\n", 4),
    (HEAD + "x:\n  " + "- " * 2000 + "1\n", 5),
    (HEAD + "".join("  " * i + f"k{i}:\n" for i in range(100)), 4 + MAX_YAML_DEPTH),
])
def test_deep_nesting_is_refused(parser: str, text: str, line: int) -> None:
    err = config_error(text)
    assert err.line == line, one_line(err)
    assert f"nested at most {MAX_YAML_DEPTH} deep" in err.message


def test_an_alias_may_not_nest_the_document_past_the_bound(parser: str) -> None:
    text = HEAD + "a: &a " + "[" * 40 + "]" * 40 + "\nb: " + "[" * 40 + "*a" + "]" * 40 + "\n"
    err = config_error(text)
    assert err.line == 5, one_line(err)
    assert "alias *a nests the document deeper than 64 levels" in err.message


def test_nesting_at_the_bound_is_fine(parser: str) -> None:
    depth = MAX_YAML_DEPTH - 1  # the top-level mapping is one level
    text = HEAD + "x: " + "[" * depth + "]" * depth + "\n"
    err = config_error(text)  # refused for the unknown key, not for its depth
    assert "unknown key 'x'" in err.message


# ---- YAML: characters ------------------------------------------------------------


@pytest.mark.parametrize("char", ["\x00", "\x07", "\x1b", "\x9b", "\ufffe"])
def test_disallowed_character_is_one_line_with_its_line(parser: str, char: str) -> None:
    err = config_error(HEAD + f"controller: {{j1: {{kind: hold{char}}}}}\n")
    text = one_line(err)
    assert err.line == 4, text
    assert f"found U+{ord(char):04X}" in err.message


# ---- YAML: values PyYAML let through as bare Python errors -----------------------


@pytest.mark.parametrize("text, found", [
    ("bus: {channel: 2020-13-45}\n", "expected a valid timestamp, found '2020-13-45'"),
    ("simulate: !!bool maybe\n", "expected a bool (true/false, yes/no, on/off), found 'maybe'"),
    ("simulate: !!int abc\n", "expected a valid int, found 'abc'"),
    ("simulate: !!float abc\n", "expected a valid float, found 'abc'"),
    ("simulate: " + "9" * 5000 + "\n", "expected a valid int, found '999"),
])
def test_bad_scalar_is_located(parser: str, text: str, found: str) -> None:
    err = config_error(text + HEAD.split("\n", 1)[1])
    assert err.line == 1, one_line(err)
    assert found in err.message


def test_integer_too_long_to_print_is_described_by_its_size() -> None:
    err = config_error(HEAD.replace("node_id: 1", "node_id: 0x" + "f" * 2000))
    assert err.message.endswith("found an integer of 8000 bits"), one_line(err)


# ---- YAML: duplicate keys as loaded ------------------------------------------------


@pytest.mark.parametrize("first, second", [
    ("1", "0x1"), ("8", "010"), ("60", "1:00"), ("1000", "1_000"), ("1", "1.0"),
    ("1.0e+3", "1000.0"), ("true", "True"), ("yes", "on"), ("1", "true"), ("~", "null"),
    ("'a'", '"a"'),
])
def test_duplicate_keys_spelled_differently(parser: str, first: str, second: str) -> None:
    err = config_error(HEAD + f"controller:\n  {first}: {{}}\n  {second}: {{}}\n")
    assert err.line == 6, one_line(err)
    assert err.message.startswith("duplicate key "), err.message
    assert "(first on line 5)" in err.message


def test_duplicate_fault_codes_in_a_yaml_device_type(tmp_path: Path) -> None:
    path = tmp_path / "servo.yaml"
    path.write_text("name: servo\ndbc: servo.dbc\nfault_codes:\n  1: over_current\n"
                    "  0x1: over_voltage\n", encoding="utf-8")
    with within_seconds(10), pytest.raises(ConfigError) as info:
        load_device_type_file(path)
    err = info.value
    assert str(err).startswith(f"{path}:5: fault_codes.0x1: duplicate key '0x1', "
                               "the same key as '1' (first on line 4)"), str(err)


def test_an_aliased_mapping_with_a_duplicate_is_reported_once_at_its_anchor(parser: str) -> None:
    err = config_error(HEAD + "a: &a {k: 1, k: 2}\nb: [*a, *a, *a]\n")
    assert err.line == 4 and "duplicate key 'k'" in err.message, one_line(err)


# ---- parse once ----------------------------------------------------------------


def test_load_system_composes_the_file_once(tmp_path: Path, registry: Registry,
                                            monkeypatch: pytest.MonkeyPatch, channel: str) -> None:
    """Composing creates each mapping node once; the old loader composed the
    text twice to load it, and once more for every error it located."""
    text = arm_yaml(channel, 2).replace("node_id: 2", "node_id: 1")  # a wire-id collision
    path = tmp_path / "robot.yaml"
    path.write_text(text, encoding="utf-8")
    created = []
    original = yaml.MappingNode.__init__

    def counting(self: yaml.MappingNode, *args: object, **kwargs: object) -> None:
        created.append(self)
        original(self, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(yaml.MappingNode, "__init__", counting)
    with within_seconds(30), pytest.raises(ConfigError) as info:
        load_system(path, registry.device_types)
    assert info.value.line == 5, str(info.value)  # located on the one tree
    assert len(created) == text.count("{") + 1  # each flow mapping and the top level, once


# ---- files ---------------------------------------------------------------------


def test_read_regular_file_refuses_what_is_not_a_regular_file(tmp_path: Path) -> None:
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    cases = {tmp_path: "a directory", fifo: "a named pipe (FIFO)",
             Path("/dev/zero"): "a character device", Path("/dev/null"): "a character device"}
    for path, kind in cases.items():
        with within_seconds(5), pytest.raises(UnreadableFile) as info:
            read_regular_file(path)
        assert info.value.reason == f"expected a regular file, found {kind}"
        assert not info.value.missing
    with pytest.raises(UnreadableFile) as info:
        read_regular_file(tmp_path / "none")
    assert info.value.missing


def test_read_regular_file_is_bounded(tmp_path: Path) -> None:
    big = tmp_path / "big.yaml"
    with open(big, "wb") as out:  # sparse: no disk used
        out.truncate(20 * 1024 * 1024)
    assert len(read_regular_file(big)) == 20 * 1024 * 1024  # a 20 MB config still loads
    assert MAX_FILE_BYTES >= 20 * 1024 * 1024
    with open(big, "wb") as out:
        out.truncate(MAX_FILE_BYTES + 1)
    with pytest.raises(UnreadableFile, match=r"expected a file of at most 64\.0 MiB, found 64\.0 MiB"):
        read_regular_file(big)
    # /proc files say they are empty: the limit holds on what is read
    with pytest.raises(UnreadableFile, match="found more than"):
        read_regular_file("/proc/self/status", limit=16)


def test_a_config_that_is_a_fifo_is_refused_without_blocking(tmp_path: Path) -> None:
    fifo = tmp_path / "robot.yaml"
    os.mkfifo(fifo)
    with within_seconds(5), pytest.raises(ConfigError) as info:
        load_config(fifo)
    assert str(info.value) == f"{fifo}: expected a regular file, found a named pipe (FIFO)"


@pytest.mark.parametrize("target", ["fifo", "/dev/zero", "missing.yaml", "."])
def test_device_types_entry_that_is_not_a_file_is_located(tmp_path: Path, registry: Registry,
                                                          target: str) -> None:
    os.mkfifo(tmp_path / "fifo")
    config = tmp_path / "robot.yaml"
    config.write_text(HEAD + f"device_types:\n  - {target}\n", encoding="utf-8")
    with within_seconds(5), pytest.raises(ConfigError) as info:
        load_system(config, registry.device_types)
    err = info.value
    assert (err.file, err.line, err.key_path) == (str(config), 5, "device_types[0]"), str(err)
    expected = {"fifo": "expected a regular file, found a named pipe (FIFO)",
                "/dev/zero": "expected a regular file, found a character device",
                "missing.yaml": "expected a device-type file, found nothing at this path",
                ".": "expected a regular file, found a directory"}[target]
    assert err.message.endswith(expected), str(err)


def test_a_dbc_that_is_a_fifo_is_refused_without_blocking(tmp_path: Path) -> None:
    fifo = tmp_path / "servo.dbc"
    os.mkfifo(fifo)
    with within_seconds(5), pytest.raises(DbcError, match="expected a regular file, found a named pipe"):
        load_dbc(fifo)


# ---- numbers and names -----------------------------------------------------------


BUS = "bus: {interface: virtual, channel: canplug-inputs"
DEVICES = HEAD.split("\n", 1)[1]


@pytest.mark.parametrize("text, key_path, message", [
    (HEAD + "tx: {command_timeout_ms: 1e20}\n", "tx.command_timeout_ms",
     "expected at most 3600000 ms (1 h), found 1e+20"),
    (HEAD + "rx: {time_budget_us: 1.0e+300}\n", "rx.time_budget_us",
     "expected at most 1000000 µs (1 s), found 1e+300"),
    (HEAD + "loop: {rate_hz: 1.0e-300}\n", "loop.rate_hz",
     "expected at least 0.01 Hz (one per 100 s), found 1e-300"),
    (BUS + ", reopen_backoff_s: [1.0e+300, 1.0e+300]}\n" + DEVICES, "bus.reopen_backoff_s[0]",
     "expected at most 3600 s (1 h), found 1e+300 (and 1 more error)"),
    (BUS + ", reopen_backoff_s: [2.0, 1.0]}\n" + DEVICES, "bus.reopen_backoff_s",
     "expected [first, longest] with first <= longest, found [2, 1]"),
    (HEAD + "controller: {j1: {frequency_hz: 1.0e+308}}\n", "controller.j1.frequency_hz",
     "expected at most 1000 Hz, found 1e+308"),
    (HEAD + "controller: {j1: {phase_deg: -400}}\n", "controller.j1.phase_deg",
     "expected at least -360 degrees, found -400"),
    (HEAD + "controller: {j1: {amplitude: 1.0e+308}}\n", "controller.j1.amplitude",
     "expected at most 1000000000, found 1e+308"),
])
def test_numbers_beyond_their_bounds(text: str, key_path: str, message: str) -> None:
    err = config_error(text)
    assert (err.key_path, err.message) == (key_path, message), one_line(err)


@pytest.mark.parametrize("device, key_path, message", [
    ("command_rate_hz: 1.0e-320", "devices[0].command_rate_hz",
     "expected at least 0.01 Hz (one per 100 s), found 1e-320"),
    ("policy: {stale_timeout_ms: 1.0e+303}", "devices[0].policy.stale_timeout_ms",
     "expected at most 3600000 ms (1 h), found 1e+303"),
    ("policy: {lost_timeout_ms: 0.01}", "devices[0].policy.lost_timeout_ms",
     "expected at least 0.1 ms, found 0.01"),
    ("sim: {silent: [[0, 1.0e+300]]}", "devices[0].sim.silent[0][1]",
     "expected at most 1000000 s (about 11.6 days), found 1e+300"),
    ("command_defaults: {kp: -1.0e+300}", "devices[0].command_defaults.kp",
     "expected at least -1000000000, found -1e+300"),
    ("signal_ranges: {MIT_Reply.position: {minimum: -1.0e+308, maximum: 1.0e+308}}",
     "devices[0].signal_ranges.MIT_Reply.position.minimum",
     "expected greater than or equal to -1000000000000, found -1e+308 (and 1 more error)"),
    ("joint: ''", "devices[0].joint", "expected a joint name, found an empty string"),
    ("joint: a/b", "devices[0].joint",
     "expected a joint name without '/' (interfaces are named <joint>/<interface>), found 'a/b'"),
    ('joint: "j\\t1"', "devices[0].joint",
     "expected a joint name of printable characters without surrounding spaces, found 'j\\t1'"),
])
def test_device_fields_beyond_their_bounds(device: str, key_path: str, message: str) -> None:
    err = config_error(HEAD.replace("joint: j1", device) if device.startswith("joint")
                       else HEAD.replace("joint: j1", f"joint: j1, {device}"))
    assert (err.key_path, err.message) == (key_path, message), one_line(err)
    assert err.line == 3


def test_zero_and_negative_keep_their_messages() -> None:
    err = config_error(HEAD + "tx: {command_timeout_ms: -1}\n")
    assert err.message == "expected greater than 0, found -1"


def test_sim_inertia_below_what_the_integration_needs() -> None:
    err = config_error(HEAD.replace("joint: j1", "joint: j1, sim: {inertia: 1.0e-6}"))
    assert err.key_path == "devices[0].sim.inertia", one_line(err)
    assert err.message.startswith("expected at least 0.00128 kg m² with damping 0.05 N m s/rad")
    assert err.message.endswith("found 1e-06")


@pytest.mark.parametrize("damping", [0.0, 0.05, 5.0, 100.0])
def test_the_least_inertia_is_stable_in_the_simulator_and_half_of_it_is_not(damping: float) -> None:
    """The bound of sim_min_inertia, against the simulator's own integration
    at its largest gains: stable at the bound, divergent below half of it
    (the stability limit the bound doubles)."""
    from canplug.sim.actuator import ActuatorPhysics

    command = {"kp": SIM_MAX_KP, "kd": SIM_MAX_KD, "position": 1.0, "velocity": 0.0, "effort": 0.0}
    outcome = {}
    for share in (1.0, 0.45):
        physics = ActuatorPhysics(inertia=share * sim_min_inertia(damping), damping=damping,
                                  torque_limit=1e9, ambient_c=25.0)
        for _ in range(2000):
            physics.advance(4 * SIM_STEP_S, command, True)
        outcome[share] = physics.position
    assert abs(outcome[1.0] - 1.0) < 1e-3, outcome
    assert not abs(outcome[0.45]) < 1e3, outcome  # diverged (or NaN)


def test_two_buses_on_one_interface_channel() -> None:
    text = ("buses:\n"
            "  - {name: front, interface: virtual, channel: 0}\n"
            "  - {name: rear, interface: virtual, channel: '0'}\n"
            "devices:\n"
            "  - {name: m1, type: cubemars_ak80_9, node_id: 1, bus: front}\n")
    err = config_error(text)
    assert (err.line, err.key_path) == (3, "buses[1].channel"), one_line(err)
    assert "like bus 'front'" in err.message


# ---- errors quote what they find, printably ---------------------------------------


def test_config_error_escapes_control_characters_and_keeps_text() -> None:
    err = ConfigError("found 'a\x1b[2J\vb\fc\nd\u2028e', 5 µs, 25 °C", file="x\x1by.yaml", line=3,
                      key_path="k\x07")
    assert str(err) == "x\\x1by.yaml:3: k\\x07: found 'a\\x1b[2J\\x0bb\\x0cc\\nd\\u2028e', 5 µs, 25 °C"
    assert err.message.startswith("found 'a\x1b")  # the attribute keeps the raw text
    assert printable("µ° ok") == "µ° ok"


def test_a_hostile_dbc_cannot_reach_the_terminal(tmp_path: Path) -> None:
    path = tmp_path / "evil.dbc"
    path.write_bytes(b'VERSION ""\n\nBO_ 25x \x1b]0;pwned\x07\x1b[2J: 8 Node\n')
    with pytest.raises(DbcError) as info:
        load_dbc(path)
    text = str(info.value)
    assert "\x1b" not in text and "\\x1b]0;pwned\\x07" in text and text.isprintable(), text


# ---- DBC files as vendors write them -------------------------------------------------

DBC = """VERSION ""

NS_ :

BS_:

BU_: Node

BO_ 256 First: 8 Node
 SG_ temperature : 0|8@1+ (1,0) [0|255] "\u00b0C" Node

"""


def test_dbc_in_cp1252_loads(tmp_path: Path) -> None:
    path = tmp_path / "vendor.dbc"
    path.write_bytes(DBC.replace('BU_: Node', 'CM_ "Stellantrieb f\u00fcr Gelenke \u2013 \u20ac";\n\nBU_: Node')
                     .encode("cp1252"))
    db = load_dbc(path)
    assert db.get_message_by_name("First").signals[0].unit == "\u00b0C"


def test_dbc_in_utf8_with_a_bom_loads(tmp_path: Path) -> None:
    path = tmp_path / "bom.dbc"
    path.write_bytes(b"\xef\xbb\xbf" + DBC.encode("utf-8"))
    assert load_dbc(path).get_message_by_name("First").signals[0].unit == "\u00b0C"


def test_dbc_with_an_explicit_encoding(tmp_path: Path) -> None:
    path = tmp_path / "latin1.dbc"
    path.write_bytes(DBC.encode("latin-1"))
    assert load_dbc(path, encoding="latin-1").get_message_by_name("First").signals[0].unit == "\u00b0C"
    with pytest.raises(DbcError, match=r":10: expected UTF-8 text, found byte 0xb0 at offset"):
        load_dbc(path, encoding="utf-8")
    with pytest.raises(DbcError, match="expected a text encoding .*, found 'klingon'"):
        load_dbc(path, encoding="klingon")


def test_dbc_with_two_messages_on_one_frame_id_is_an_error_without_log_lines(
        tmp_path: Path, caplog: pytest.LogCaptureFixture, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "dup.dbc"
    path.write_text(DBC + 'BO_ 256 Second: 8 Node\n SG_ b : 0|8@1+ (1,0) [0|255] "" Node\n',
                    encoding="utf-8")
    with caplog.at_level(logging.DEBUG), pytest.raises(DbcError) as info:
        load_dbc(path)
    assert str(info.value) == (f"{path}:12: two messages on standard frame id 0x100: 'First' and "
                               "'Second'; expected one message per frame id")
    assert not [r for r in caplog.records if r.name.startswith("cantools")], caplog.records
    assert capsys.readouterr().err == ""


def test_dbc_with_two_messages_of_one_name_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "dup.dbc"
    path.write_text(DBC + 'BO_ 257 First: 8 Node\n SG_ b : 0|8@1+ (1,0) [0|255] "" Node\n',
                    encoding="utf-8")
    with pytest.raises(DbcError, match=r":12: two messages named 'First'; expected one"):
        load_dbc(path)


def test_standard_and_extended_frames_of_one_number_are_distinct(tmp_path: Path) -> None:
    path = tmp_path / "mixed.dbc"
    extended = 0x100 | 0x80000000
    path.write_text(DBC + f'BO_ {extended} Ext: 8 Node\n SG_ b : 0|8@1+ (1,0) [0|255] "" Node\n',
                    encoding="utf-8")
    assert [m.name for m in load_dbc(path).messages] == ["First", "Ext"]
