"""A broken plugin, however it breaks, is one line and never a hang: an
exception whose text cannot be had, a plugin that asks for input, a
simulator model that cannot be imported or ends its thread. Each runs as an
installed distribution in a ``canplug`` subprocess (the pin of the suite
widened to it); timeouts are a safety net against a hang, not a measure."""

from __future__ import annotations

import os
import random
import subprocess
import sys
from pathlib import Path

from canplug.errors import exception_text

from conftest import PINNED_PLUGINS

TIMEOUT_S = 60.0
GROUP = "ff11:7079:7468:6f6e:6465:6d6f:6d63:6173"  # interface-local IPv6 multicast

SERVO = '''
from pathlib import Path
from canplug import (AddressingSpec, CommandInterfaceSpec, CommandSpec, DeviceType, DeviceTypeSpec,
                     FeedbackSpec, StateInterfaceSpec, hookimpl)
from canplug_cubemars import mit_device_type

@hookimpl
def canplug_device_types():
    t = mit_device_type("ak80_9")
    return [type(t)(t.spec.model_copy(update={"name": "broken_servo", "sim_model": "broken"}))]
'''


def _site(tmp_path: Path, module: str, extra: dict[str, str] | None = None) -> Path:
    """An installed distribution ``broken-plug`` (entry point ``broken``) whose
    module is ``module``, plus ``extra`` modules beside it."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "broken_plug.py").write_text(module, encoding="utf-8")
    for name, text in (extra or {}).items():
        (site / f"{name}.py").write_text(text, encoding="utf-8")
    info = site / "broken_plug-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-plug\nVersion: 1.0\n",
                                   encoding="utf-8")
    (info / "entry_points.txt").write_text("[canplug]\nbroken = broken_plug\n", encoding="utf-8")
    return site


def _canplug(site: Path, cwd: Path, *args: str, stdin: int | None = None
             ) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(site), "CANPLUG_PLUGINS": f"{PINNED_PLUGINS},broken"}
    return subprocess.run([sys.executable, "-m", "canplug", *args], cwd=cwd, env=env, stdin=stdin,
                          capture_output=True, text=True, timeout=TIMEOUT_S, check=False)


def _config(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "config.yaml"
    path.write_text(text, encoding="utf-8")
    return path


class _TextRaises(Exception):
    def __str__(self) -> str:
        return [][0]  # type: ignore[no-any-return]


def test_the_text_of_any_exception_can_be_had() -> None:
    assert exception_text(ValueError("x")) == "x"
    assert exception_text(_TextRaises()) == "(its text cannot be shown: str() raised IndexError)"


def test_strict_plugins_with_an_exception_whose_text_raises_is_its_one_line(tmp_path: Path) -> None:
    site = _site(tmp_path, "class E(Exception):\n    def __str__(self):\n        return [][0]\n"
                           "raise E()\n")
    for strict in ((), ("--strict-plugins",)):
        result = _canplug(site, tmp_path, *strict, "plugins")
        assert "Traceback" not in result.stderr, result.stderr
        line = ("plugin 'broken' (broken-plug 1.0): import of 'broken_plug' failed: E: (its text "
                "cannot be shown: str() raised IndexError)")
        if strict:
            assert result.returncode == 2
            assert result.stderr.splitlines() == [f"error: {line}"]
        else:
            assert result.returncode == 0
            assert f"warning: {line}" in result.stderr.splitlines()


def test_a_plugin_that_asks_for_input_is_broken_not_a_hang(tmp_path: Path) -> None:
    site = _site(tmp_path, "answer = input('licence key: ')\n")
    config = _config(tmp_path, "bus: {interface: virtual, channel: ask}\n"
                               "devices:\n  - {name: m1, type: cubemars_ak80_9, node_id: 1}\n")
    read_end, write_end = os.pipe()  # a standard input that stays open and never says anything
    try:
        result = _canplug(site, tmp_path, "check", str(config), stdin=read_end)
    finally:
        os.close(read_end)
        os.close(write_end)
    assert result.returncode == 0, result.stderr
    assert ("warning: plugin 'broken' (broken-plug 1.0): import of 'broken_plug' failed: "
            "EOFError: EOF when reading a line") in result.stderr.splitlines()
    assert "licence key" not in result.stdout


def test_a_simulator_model_that_exits_at_import_is_one_error_line(tmp_path: Path) -> None:
    site = _site(tmp_path, SERVO + "\n@hookimpl\ndef canplug_sim_models():\n"
                                   "    return {'broken': 'broken_model:Model'}\n",
                 {"broken_model": "print('hello from the model')\nimport sys\nsys.exit(0)\n"})
    config = _config(tmp_path, "bus: {interface: virtual, channel: lazy}\n"
                               "devices:\n  - {name: m1, type: broken_servo, node_id: 1}\n"
                               "simulate: true\n")
    for command in (("check", str(config), "--json"), ("run", str(config), "--duration", "0.1")):
        result = _canplug(site, tmp_path, *command)
        assert result.returncode == 2, (command, result.stderr)
        errors = [line for line in result.stderr.splitlines() if line.startswith("error: ")]
        assert errors == [f"error: {config}:3: devices[0].type: plugin 'broken': simulator model "
                          "'broken_model:Model' cannot be imported: SystemExit: 0"], result.stderr
        assert "hello from the model" not in result.stdout  # stdout may carry JSON
        assert "warning: canplug.plugins: plugin 'broken' printed: hello from the model" in \
            result.stderr.splitlines()


def test_canplug_sim_answers_promptly_when_a_plugins_model_ends_its_thread(tmp_path: Path) -> None:
    model = ("from canplug.sim import GenericSim\n"
             "class Model(GenericSim):\n"
             "    def tick(self, now_ns):\n"
             "        raise SystemExit('the model gave up')\n")
    site = _site(tmp_path, SERVO + "\n@hookimpl\ndef canplug_sim_models():\n"
                                   "    return {'broken': 'broken_model:Model'}\n",
                 {"broken_model": model})
    port = random.randint(20000, 60000)
    config = _config(tmp_path, f"bus: {{interface: udp_multicast, channel: '{GROUP}', "
                               f"options: {{port: {port}}}}}\n"
                               "devices:\n  - {name: m1, type: broken_servo, node_id: 1}\n")
    # no --duration: without the fix it served on, silently, for ever
    result = _canplug(site, tmp_path, "sim", str(config))
    assert result.returncode == 1, result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("error: ")]
    assert errors == [f"error: {config}: the simulator stopped: SystemExit: the model gave up"]
