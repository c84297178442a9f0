"""``check``, ``run``, ``record``, ``decode`` and ``export-dbc`` on the bundled
YAML-only drives' examples (issues 21 and 22): examples/rmdx3.yaml,
examples/damiao3.yaml and examples/cybergear3.yaml (29-bit ids with data in
them), each three simulated motors, as a user runs them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import can
import cantools
import pytest

from canplug import CanSystem, load_plugins
from canplug.config import load_system

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
CASES = {
    "rmdx3": {"devices": ["base", "wheel", "arm"], "roles": {
        "command position", "command velocity", "command torque", "query status1",
        "query status2", "query fine_angle", "query version", "stream reply", "stream status1",
        "action motor_off"}},
    "damiao3": {"devices": ["hip", "knee", "ankle"], "roles": {
        "command mit", "stream feedback", "action enable", "action disable"}},
    "cybergear3": {"devices": ["hip", "knee", "ankle"], "roles": {
        "command mit", "stream feedback", "stream fault_report", "action enable",
        "action operation_mode", "action stop", "query mech_pos", "query vbus", "stream mech_pos",
        "stream vbus", "query device_id", "stream device_id"},
        # the knee's simulated fault from 1.5 s to 2 s: two faults confirmed, then cleared
        "duration": "3", "fault_lines": ["device knee: fault motor: over_current", "device knee: fault report: "
                        "driver_chip_fault"]},
}


def _cli(*args: str | Path, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "canplug", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=120, check=False)


def _copy(tmp_path: Path, name: str) -> Path:
    """The example on a channel of its own."""
    text = (EXAMPLES / f"{name}.yaml").read_text(encoding="utf-8")
    channel = f"canplug-{name}"
    assert f"channel: {channel}" in text
    path = tmp_path / f"{name}.yaml"
    path.write_text(text.replace(f"channel: {channel}", f"channel: {channel}-{tmp_path.name}"),
                    encoding="utf-8")
    return path


@pytest.mark.parametrize("name", sorted(CASES))
def test_check_run_record_decode_and_export(tmp_path: Path, name: str) -> None:
    case = CASES[name]
    config = _copy(tmp_path, name)
    checked = _cli("check", config, "--json", cwd=tmp_path)
    assert checked.returncode == 0, checked.stderr
    summary = json.loads(checked.stdout)
    assert summary["valid"] and summary["warnings"] == []
    assert [d["name"] for d in summary["devices"]] == case["devices"]

    log = tmp_path / "run.blf"
    ran = _cli("run", config, "--duration", str(case.get("duration", "1.5")), "--json", "--record",
               log, cwd=tmp_path)
    assert ran.returncode == 0, ran.stderr
    expected = case.get("fault_lines", [])
    # a stream's health may waver on a loaded machine (a host stall of 20 ms); any
    # other warning is the configuration's or the run's: only the case's fault lines
    warnings = [line for line in ran.stderr.splitlines()
                if "warning" in line and not line.startswith("warning: canplug.health:")]
    assert "Traceback" not in ran.stderr, ran.stderr
    assert len(warnings) == len(expected) and all(
        any(e in line for line in warnings) for e in expected), ran.stderr
    snapshots = [json.loads(line) for line in ran.stdout.splitlines()]
    final = snapshots[-1]
    assert sorted(final["devices"]) == sorted(case["devices"])
    for device in case["devices"]:
        share = sum(s["devices"][device]["health"] == "ok" for s in snapshots) / len(snapshots)
        assert share >= 0.6, (device, share)
        assert final["devices"][device]["rx"] > 300, device
        assert final["devices"][device]["fault"] is None
        for query in final["devices"][device].get("queries", {}).values():
            assert query["answered"] > 0 and query["failed"] == 0, (device, query)

    decoded = _cli("decode", log, config, cwd=tmp_path)
    assert decoded.returncode == 0, decoded.stderr
    roles = {" ".join(line.split()[4:6]) for line in decoded.stdout.splitlines() if line.strip()}
    assert case["roles"] <= roles, sorted(roles)

    out = tmp_path / "wire.dbc"
    exported = _cli("export-dbc", config, out, cwd=tmp_path)
    assert exported.returncode == 0, exported.stderr
    db = cantools.database.load_file(str(out))
    frames = [msg for msg in can.BLFReader(str(log)) if not msg.is_error_frame]
    known = {m.frame_id for m in db.messages}
    # a message with data in its id is in the DBC on its id with the data bits 0
    # (export-dbc warns of it): its frames are found there once those bits are masked
    system = CanSystem(load_system(config, load_plugins(strict=True).device_types).spec,
                       load_plugins(strict=True).device_types)
    masked = [(r.free_mask, r.wire_id) for d in system.devices for r in d.routes() if r.free_mask]
    if masked:
        assert "carries data in its id" in exported.stderr, exported.stderr

    def dbc_id(ident: int) -> int:
        return next((wire for data, wire in masked if ident & ~data == wire), ident)

    on_wire = {dbc_id(msg.arbitration_id) for msg in frames}
    assert on_wire <= known, sorted(hex(i) for i in on_wire - known)
    by_id = {m.frame_id: m for m in db.messages}  # (cantools keys an extended id with bit 31)
    for msg in frames[:200]:  # every frame decodes with the exported DBC
        by_id[dbc_id(msg.arbitration_id)].decode(bytes(msg.data))
