"""The README's "Using the engine from Python" loop runs as written (issue 21,
item 5): its code block is taken from README.md and run, from the
repository's root as the README's quickstart is, on the simulated devices
``simulate: true`` asks for, with the queries sent and in the snapshot."""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Any

import pytest

from canplug import CanSystem, load_config, load_plugins

ROOT = Path(__file__).resolve().parent.parent
SECTION = "## Using the engine from Python"


def readme_block() -> str:
    """The first Python code block of the README's section."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text[text.index(SECTION):]
    match = re.search(r"```python\n(.*?)```", section, re.DOTALL)
    assert match is not None, "the section has no python block"
    return match.group(1)


def _run(code: str, monkeypatch: pytest.MonkeyPatch) -> dict[str, Any]:
    monkeypatch.chdir(ROOT)  # the README's paths are the repository's
    namespace: dict[str, Any] = {"__name__": "__readme__"}
    exec(compile(code, "README.md", "exec"), namespace)  # noqa: S102 - the README's own code
    return namespace


def test_the_readme_loop_runs_as_written(monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    namespace = _run(readme_block(), monkeypatch)
    snapshot = namespace["snapshot"]
    devices = snapshot["devices"]
    assert sorted(devices) == ["elbow", "shoulder_pitch", "shoulder_yaw", "wrist"]
    assert all(d["rx"] > 500 for d in devices.values()), {n: d["rx"] for n, d in devices.items()}
    # commanded to 0.5 rad with kp 20: the simulated joint got there
    assert snapshot["joints"]["j1"]["position"] == pytest.approx(0.5, abs=0.05)
    assert devices["shoulder_yaw"]["health"] == "ok"
    out = capsys.readouterr().out.split()
    assert float(out[0]) == pytest.approx(0.5, abs=0.05) and out[1] == "ok"


def test_the_same_loop_sends_queries_and_shows_them(monkeypatch: pytest.MonkeyPatch) -> None:
    joints = ("fl_hip", "fl_knee", "fr_hip", "fr_knee", "rl_hip", "rl_knee", "rr_hip", "rr_knee")
    block = readme_block()
    assert '("j1", "j2", "j3", "j4")' in block
    code = (block.replace("examples/arm4.yaml", "examples/quadruped.yaml")
            .replace('("j1", "j2", "j3", "j4")', repr(joints))
            .replace('["j1"]', '["fl_hip"]').replace("shoulder_yaw", "fl_hip"))
    namespace = _run(code, monkeypatch)
    queries = namespace["snapshot"]["devices"]["power"]["queries"]
    assert queries and all(q["sent"] > 0 and q["answered"] > 0 for q in queries.values()), queries


def test_a_bare_system_says_nothing_simulates_it(caplog: pytest.LogCaptureFixture,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(ROOT)
    spec = load_config(ROOT / "examples" / "arm4.yaml")
    system = CanSystem(spec, load_plugins().device_types)
    with caplog.at_level(logging.WARNING, logger="canplug.system"):
        system.configure()
    system.shutdown()
    assert any("nothing simulates the devices on bus arm" in r.getMessage()
               and "build_app" in r.getMessage()
               for r in caplog.records), caplog.records
