"""The oracle on devices nobody here wrote (``tests/oracle/probe``): the
probe ``probe_rmd``, an RMD-X-like drive whose command replies and query
answers share one multiplexed wire id, with a bit-mask fault inside one
multiplexer branch (and, as ``probe_rmd_scaled_code``, a scaled fault code
named by a raw-keyed value table); and ``probe_sensor``, a broadcast on a
fixed 29-bit id, the addressing scheme and id width no bundled type uses.

Drawn among the bundled and tutorial types, without coalescing, every value
must match the oracle, and a recording must decode and replay to it. What
the oracle found beyond that (issue 18, items 3, 5 and 6, and a query whose
payload selects no frame of its request) has a test of its own here.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest
from hypothesis import example, given

from canplug import CanSystem, FakeClock, load_config_text
from canplug.config import check_budget
from canplug.errors import ConfigError

from oracle import catalog
from oracle.harness import DeviceDraw, Run, Scenario, run_scenario
from oracle.probe import DBC
from oracle.recorded import check_decode, check_replay
from oracle.strategies import TYPE_NAMES, scenarios, schemes_of
from test_oracle import _report, _run, _settings

EXAMPLES = max(1, int(os.environ.get("CANPLUG_ORACLE_EXAMPLES", "200")) // 4)
TYPES = ("probe_rmd", "probe_sensor", *TYPE_NAMES)


def _probe(scenario: Scenario, *, stop_at_first: bool = True) -> Run:
    return run_scenario(scenario, device_types=catalog.probe_types(),
                        models=catalog.probe_sim_models(), stop_at_first=stop_at_first)


def _recorded(scenario: Scenario) -> tuple[Run, list[str], list[str]]:
    types = catalog.probe_types()
    with tempfile.TemporaryDirectory(prefix="canplug-oracle-") as tmp:
        log, config = Path(tmp) / "run.log", Path(tmp) / "config.yaml"
        run = run_scenario(scenario, record=log, device_types=types,
                           models=catalog.probe_sim_models(), stop_at_first=False)
        config.write_text(run.config_text, encoding="utf-8")
        decoded, _ = check_decode(run, log, types)
        replayed, _ = check_replay(run, log, config, types)
    return run, decoded, replayed


PROBES = Scenario(
    (DeviceDraw("probe_rmd", 1, faults=((0.01, 16), (0.03, 0))), DeviceDraw("probe_sensor", 9),
     DeviceDraw("cubemars_ak10_9", 2), DeviceDraw("cubemars_ak80_9", 1),
     DeviceDraw("probe_rmd", 2, bus=1), DeviceDraw("odrive_torque", 3, bus=1),
     DeviceDraw("probe_sensor", 0, bus=1, faults=((0.02, 0x81),))),
    buses=2, rate_hz=200.0, cycles=16, coalesce=False, seed=3)
"""Both probes on two buses, among mixed CubeMars models: tried first, every run."""


def test_the_probe_among_every_type_matches_the_oracle_without_coalescing() -> None:
    types, models = catalog.probe_types(), catalog.probe_sim_models()

    seen: list[Scenario] = []

    @_settings(EXAMPLES)
    @given(scenarios(types=TYPES, device_types=types, coalesce=False))
    @example(PROBES)
    def check(scenario: Scenario) -> None:
        run = _run(scenario, device_types=types, models=models)
        seen.append(scenario)
        assert not run.mismatches, _report(run)

    check()
    drawn = {d.type for s in seen for d in s.devices}
    assert {"probe_rmd", "probe_sensor"} <= drawn, drawn
    assert "fixed" in set().union(*(schemes_of(types[t]) for t in drawn))


FAULTY = Scenario((DeviceDraw("probe_rmd", 1, faults=((0.05, 16), (0.2, 0), (0.25, 0x1002))),),
                  rate_hz=200.0, cycles=80, coalesce=False)
"""A fault in the error branch that comes, clears, and comes back as two flags."""


def test_a_fault_in_a_multiplexer_branch_comes_and_clears_as_the_branch_says() -> None:
    run = _probe(FAULTY, stop_at_first=False)
    assert not run.mismatches, _report(run)
    oracle = run.oracle
    assert oracle is not None
    fault = oracle.device("d0").faults[0]
    assert (fault.value, fault.events) == (0x1002, 2)  # really raised, cleared and raised again


def test_the_probe_recorded_decodes_and_replays_to_its_received_values() -> None:
    run, decoded, replayed = _recorded(FAULTY)
    received = [p for p in decoded if ", sent," not in p]
    assert not run.mismatches and not received, _report(run, received)


def test_coalescing_keeps_a_reply_that_shares_its_id_with_a_query_answer() -> None:
    run = _probe(Scenario((DeviceDraw("probe_rmd", 1),), rate_hz=200.0, cycles=12,
                                   coalesce=True))
    assert not run.mismatches, _report(run)


def test_a_scaled_fault_code_is_the_raw_code_named_by_its_value_table() -> None:
    scenario = Scenario((DeviceDraw("probe_rmd_scaled_code", 1),), rate_hz=200.0, cycles=40,
                        coalesce=False)
    run = _probe(scenario, stop_at_first=False)
    assert not run.mismatches, _report(run)


def test_decode_labels_a_query_request_on_a_multiplexed_command_id_as_a_query() -> None:
    run, decoded, _ = _recorded(FAULTY)
    assert not decoded, "\n".join(decoded[:6])


def test_replay_counts_the_missed_replies_the_live_run_counted() -> None:
    _, _, replayed = _recorded(FAULTY)
    assert not replayed, "\n".join(replayed[:6])


# ---- found on the way: not in issue 18 --------------------------------------------------------

def test_the_probe_dbc_needs_a_branch_for_each_read(tmp_path: Path, channel: str) -> None:
    """Kept so the next test stays honest: without the pad signals, cantools
    itself refuses to encode a read (a multiplexer value needs a branch)."""
    import cantools

    text = DBC.read_text(encoding="utf-8")
    assert " SG_ status_pad m156 " in text and " SG_ errors_pad m154 " in text
    bare = tmp_path / "bare.dbc"
    bare.write_text("\n".join(line for line in text.splitlines() if "_pad m" not in line),
                    encoding="utf-8")
    message = cantools.database.load_file(str(bare)).get_message_by_name("RMD_Command")
    with pytest.raises(cantools.database.EncodeError):
        message.encode({"cmd": 156})


def test_check_refuses_a_query_payload_that_no_frame_of_the_request_can_carry(
        tmp_path: Path, channel: str) -> None:
    from oracle.probe import probe_rmd

    text = DBC.read_text(encoding="utf-8")
    bare = tmp_path / "bare.dbc"
    bare.write_text("\n".join(line for line in text.splitlines() if "_pad m" not in line),
                    encoding="utf-8")
    device_type = probe_rmd()
    device_type = type(device_type)(device_type.spec.model_copy(update={"dbc": bare}))
    spec = load_config_text(f"bus: {{interface: virtual, channel: {channel}}}\n"
                            "devices: [{name: m, type: probe_rmd, node_id: 1}]\n")
    with pytest.raises(ConfigError, match=r"feedback\.\w+\.payload: query '\w+' cannot be sent: "
                                          r".*multiplexer is 156.0, which selects no frame") as caught:
        system = CanSystem(spec, {"probe_rmd": device_type}, clock=FakeClock(), watchdog_thread=False)
        check_budget(system)
    assert caught.value.key_path == "devices[0].type"
