"""``canplug check --verbose``: per device type the configuration uses, the
DBC messages not compiled to generated code and why, one line each, or that
all are compiled."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from conftest import EXAMPLES

from canplug import load_plugins


def _canplug(*args: str | Path, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "canplug", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=60, check=False)


def huge_dbc() -> str:
    """A DBC with a multiplexed message canplug compiles (Status) and one whose
    three multiplexers select 8 x 8 x 8 = 512 frames, beyond what it generates."""
    lines = ['VERSION ""', "", "", "NS_ :", "\tSG_MUL_VAL_", "", "BS_:", "", "BU_: Host Board", "", "",
             "BO_ 16 Status: 8 Board",
             ' SG_ Page M : 0|4@1+ (1,0) [0|15] "" Host',
             ' SG_ temp : 8|8@1+ (1,-40) [-40|215] "degC" Host',
             ' SG_ volts m0 : 16|16@1+ (0.001,0) [0|65.535] "V" Host',
             ' SG_ amps m1 : 16|16@1- (0.01,0) [-327.68|327.67] "A" Host',
             "", "BO_ 32 Huge: 8 Board"]
    for name, start in (("A", 0), ("B", 4), ("C", 8)):
        lines.append(f' SG_ {name} M : {start}|4@1+ (1,0) [0|15] "" Host')
    for k, name in enumerate("ABC"):
        lines += [f' SG_ {name}{v} m{v} : {16 + 16 * k}|16@1+ (1,0) [0|65535] "" Host' for v in range(8)]
    lines += ["", ""]
    lines += [f"SG_MUL_VAL_ 32 {name}{v} {name} {v}-{v};" for name in "ABC" for v in range(8)]
    return "\n".join(lines) + "\n"


def board_config(tmp_path: Path) -> Path:
    (tmp_path / "board.dbc").write_text(huge_dbc(), encoding="utf-8")
    (tmp_path / "board.yaml").write_text(
        "name: mux_board\n"
        "description: a board with multiplexed messages (tests)\n"
        "dbc: board.dbc\n"
        "addressing: {scheme: offset}\n"
        "feedback:\n"
        "  status: {message: Status, kind: broadcast}\n"
        "state_interfaces:\n"
        "  temperature: {signal: temp, scope: device}\n", encoding="utf-8")
    config = tmp_path / "config.yaml"
    config.write_text("device_types: [board.yaml]\n"
                      f"bus: {{interface: virtual, channel: verbose-{tmp_path.name}}}\n"
                      "devices:\n"
                      "  - {name: b1, type: mux_board, node_id: 1}\n"
                      "  - {name: b2, type: mux_board, node_id: 2}\n"
                      "  - {name: m1, type: cubemars_ak80_9, node_id: 3, joint: j1}\n", encoding="utf-8")
    return config


def test_verbose_lists_the_message_not_compiled_and_why(tmp_path: Path) -> None:
    config = board_config(tmp_path)
    result = _canplug("check", "--verbose", config, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    report = [line for line in result.stdout.splitlines() if line.startswith(("codecs of", "  Huge"))]
    # the bundled DBC where this install has it (the checkout, or site-packages)
    mit_dbc = load_plugins(strict=True).device_types["cubemars_ak80_9"].spec.dbc
    assert report == [
        f"codecs of device type mux_board ({tmp_path / 'board.dbc'}): 2 message(s), "
        "1 not compiled to generated code:",
        "  Huge: not compiled: its multiplexers select 512 distinct frames, more than the 256 "
        "generated per message; decoded and encoded signal by signal (not by cantools)",
        f"codecs of device type cubemars_ak80_9 ({mit_dbc}): "
        "2 message(s), all compiled to generated code (none coded signal by signal)",
    ]  # one entry per device type (two boards, one report), the multiplexed Status compiled


def test_verbose_json_has_the_codec_report(tmp_path: Path) -> None:
    config = board_config(tmp_path)
    result = _canplug("check", "--verbose", "--json", config, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    codecs = json.loads(result.stdout.splitlines()[-1])["codecs"]
    assert [c["device_type"] for c in codecs] == ["mux_board", "cubemars_ak80_9"]
    assert codecs[0]["messages"] == 2
    assert [(f["message"], f["used"]) for f in codecs[0]["not_compiled"]] == [("Huge", False)]
    assert "512 distinct frames" in codecs[0]["not_compiled"][0]["reason"]
    assert codecs[1]["not_compiled"] == []


def test_without_verbose_there_is_no_codec_report(tmp_path: Path) -> None:
    config = board_config(tmp_path)
    result = _canplug("check", config, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "codecs of" not in result.stdout and "Huge" not in result.stdout
    result = _canplug("check", "--json", config, cwd=tmp_path)
    assert "codecs" not in json.loads(result.stdout.splitlines()[-1])


def test_verbose_on_an_example_says_every_message_is_compiled(tmp_path: Path) -> None:
    result = _canplug("check", "-v", EXAMPLES / "odrive2.yaml", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    report = [line for line in result.stdout.splitlines() if line.startswith("codecs of")]
    assert len(report) == 1 and report[0].startswith("codecs of device type odrive_position (")
    assert report[0].endswith("all compiled to generated code (none coded signal by signal)")
