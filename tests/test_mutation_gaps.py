"""The gaps a mutation run found in the run-time core (issue "every value
right", item 10): two planted bugs that no test caught. Each test here
fails with its bug planted (``scripts/mutation_score.py`` plants both, among
the others, and checks it)."""

from __future__ import annotations

from pathlib import Path

import can
import cantools
import pytest

from canplug import CanSystem, FakeClock, compile_message, load_config_text, load_dbc
from canplug.config import load_device_type_file
from canplug.signal_codec import SignalCodec

_TWO_MATCH_DBC = """VERSION ""

NS_ :

BS_:

BU_: Host Dev

BO_ 80 Answer: 4 Dev
 SG_ page : 0|8@1+ (1,0) [0|255] "" Host
 SG_ index : 8|8@1+ (1,0) [0|255] "" Host
 SG_ value : 16|16@1- (0.5,0) [-16384|16383.5] "" Host
"""

_TWO_MATCH_TYPE = """name: two_match
dbc: answer.dbc
addressing: {scheme: fixed}
feedback:
  first: {message: Answer, kind: broadcast, period_ms: 10, match: {page: 1, index: 2}}
  second: {message: Answer, kind: broadcast, period_ms: 10, match: {page: 1, index: 3}}
state_interfaces:
  first: {signal: value, scope: device, stream: first}
  second: {signal: value, scope: device, stream: second}
"""


def test_a_stream_matched_by_two_signals_takes_only_frames_equal_in_both(
        tmp_path: Path, channel: str) -> None:
    """A frame that equals a stream's ``match`` in one signal but not the
    other is not that stream's (the mutant: every signal must differ to skip
    a stream, ``any`` made ``all``)."""
    (tmp_path / "answer.dbc").write_text(_TWO_MATCH_DBC)
    (tmp_path / "two_match.yaml").write_text(_TWO_MATCH_TYPE)
    device_type = load_device_type_file(tmp_path / "two_match.yaml")
    system = CanSystem(load_config_text(f"bus: {{interface: virtual, channel: {channel}}}\n"
                                        "devices: [{name: d, type: two_match, node_id: 0}]\n"
                                        "rx: {coalesce: false}\n"),
                       {"two_match": device_type}, clock=FakeClock(), watchdog_thread=False)
    answer = cantools.database.load_string(_TWO_MATCH_DBC).get_message_by_name("Answer")
    system.configure()
    try:
        with can.Bus(interface="virtual", channel=channel) as peer:
            for page, index, value in ((1, 2, 10.5), (1, 3, -4.0), (1, 4, 99.0), (2, 2, 77.0)):
                peer.send(can.Message(arbitration_id=0x50, is_extended_id=False,
                                      data=answer.encode({"page": page, "index": index,
                                                          "value": value})))
            system.read()
        device = system.device("d")
        assert (system.get_state("d/first"), system.get_state("d/second")) == (10.5, -4.0)
        assert (device.stream_named("first").rx, device.stream_named("second").rx) == (1, 1)
        assert device.unmatched == 2  # (1, 4) and (2, 2): equal to a match in one signal only
    finally:
        system.shutdown()


def _signal(minimum: float, maximum: float, length: int = 8, scale: float = 1.0) -> SignalCodec:
    return SignalCodec("s", False, 0, length, False, scale, 0.0, minimum, maximum, 0)


@pytest.mark.parametrize(("signal", "value", "raw"), [
    (_signal(0, 100), 150.0, 100),       # above the DBC maximum, inside the bit field
    (_signal(0, 100), 1e9, 100),
    (_signal(0, 1000), 500.0, 255),      # inside a sloppy DBC range, beyond the 8-bit field
    (_signal(-5, 5, length=4, scale=0.5), 7.0, 10),
])
def test_the_generic_path_clamps_above_the_maximum(signal: SignalCodec, value: float, raw: int) -> None:
    """:meth:`SignalCodec.to_raw`, what actions, the generic encoder and the
    DBC export use, clamps a value above the signal's maximum (and above what
    its bit field holds) and says so (the mutant: the upper clamp dropped)."""
    assert signal.to_raw(value) == (raw, True)
    top = min(signal.maximum, signal.raw_high * signal.scale + signal.offset)
    assert signal.to_raw(top) == (raw, False)  # the largest value it holds: no clamp


_WIDE_MUX_DBC = """VERSION ""

NS_ :

BS_:

BU_: Host Dev

BO_ 96 Wide: 8 Host
 SG_ sel M : 0|16@1+ (1,0) [0|65535] "" Dev
 SG_ level m1 : 16|8@1+ (1,0) [0|100] "" Dev
"""


def test_a_message_coded_signal_by_signal_clamps_above_the_maximum(tmp_path: Path) -> None:
    """A multiplexed message whose value table selects more frames than are
    generated is coded signal by signal: a value above the maximum is
    clamped there too, as cantools' range would refuse it."""
    table = " ".join(f'{v} "v{v}"' for v in range(300))
    path = tmp_path / "wide.dbc"
    path.write_text(_WIDE_MUX_DBC + f"\nVAL_ 96 sel {table} ;\n", encoding="utf-8")
    codec = compile_message(load_dbc(path), "Wide")
    assert codec.fallback_reason is not None  # the signal-by-signal path
    data, clamped = codec.encode({"sel": 1.0, "level": 250.0})
    assert clamped == 1 and data[2] == 100
