"""The bad-input corpus (``tests/bad_inputs/``): every case must be refused
with one error line naming the file and the place, never a traceback.

The conventions (what ``expected.txt`` holds, what is checked) are in
``tests/bad_inputs/README.md``. CLI cases run ``canplug check`` and
``canplug run`` (batched in a few worker processes, see below); plugin cases
load ``plugin.py`` in-process.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path

import pytest

from canplug import ConfigError, PluginError
from canplug.config import load_system
from canplug.plugins import ENTRY_POINT_GROUP, Registry, load_plugins

CORPUS = Path(__file__).resolve().parent / "bad_inputs"
CASES = sorted(p.name for p in CORPUS.iterdir() if p.is_dir())
PLUGIN_CASES = [name for name in CASES if (CORPUS / name / "plugin.py").is_file()]
CLI_CASES = [name for name in CASES if name not in PLUGIN_CASES]
COMMANDS = {"check": (), "run": ("--duration", "0.1")}

# Faults of the file as a whole: there is no line or key to point at.
WHOLE_FILE = {"05_empty_file", "06_only_comments", "92_config_is_a_directory"}

PLUGIN_NAME = "acme"  # the entry-point name plugin cases are loaded under
PLUGIN_MODULE = "plugin"  # plugin.py, imported from the case directory

_KEY_PATH = r"[A-Za-z_][A-Za-z0-9_]*(?:\[\d+\]|\.[A-Za-z0-9_]+)*"


def expected_pattern(case: str) -> re.Pattern[str]:
    """The compiled ``expected.txt`` of ``case``: literal text, ``{dir}`` the
    case directory, ``...`` any text on the line."""
    lines = (CORPUS / case / "expected.txt").read_text(encoding="utf-8").splitlines()
    assert len(lines) == 1 and lines[0].strip(), f"{case}/expected.txt: expected one non-empty line"
    text = lines[0].replace("{dir}", str(CORPUS / case))
    return re.compile(".*?".join(re.escape(part) for part in text.split("...")))


def assert_matches(case: str, message: str) -> None:
    pattern = expected_pattern(case)
    expected = (CORPUS / case / "expected.txt").read_text(encoding="utf-8").strip()
    assert pattern.fullmatch(message), (
        f"\n{case}: the error does not match expected.txt\n"
        f"  actual:   {message.replace(str(CORPUS / case), '{dir}')}\n"
        f"  expected: {expected}"
    )


def assert_located(case: str, message: str) -> None:
    """``message`` names the configuration file, then a line or a key path."""
    config = re.escape(str(CORPUS / case / "config.yaml"))
    if case in WHOLE_FILE:
        assert re.match(rf"{config}: ", message), message
        return
    assert re.match(rf"{config}(?::\d+: |: {_KEY_PATH}: )", message), (
        f"{case}: expected 'FILE:LINE: ' or 'FILE: KEY.PATH: ' at the start, found {message!r}"
    )


# ---- the corpus itself --------------------------------------------------------


def test_corpus_is_complete() -> None:
    assert len(CASES) >= 30
    assert (CORPUS / "README.md").is_file()
    for case in CASES:
        assert re.fullmatch(r"\d\d_[a-z0-9_]+", case), case
        assert (CORPUS / case / "config.yaml").exists(), case
        expected_pattern(case)  # one line, and a valid pattern
    assert WHOLE_FILE <= set(CLI_CASES)
    assert len({case[:2] for case in CASES}) == len(CASES), "case numbers must be unique"


# ---- CLI cases: canplug check / canplug run ----------------------------------
#
# By default the commands run batched: a few worker processes (started like
# `python -m canplug`, in an empty working directory) each call
# canplug.cli.main() for a share of the (case, command) pairs, with stdout and
# stderr captured per call, and an escaping exception rendered as the
# interpreter would (a traceback, status 1). One interpreter start-up costs
# about as much as 50 checks. CANPLUG_BAD_INPUTS_ISOLATED=1 runs one
# `python -m canplug` process per pair instead (slower, the exact contract).

_WORKER = r"""
import contextlib, io, json, sys, traceback
from canplug.cli import main
results = []
for argv in json.load(sys.stdin):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            status = main(argv)
        except SystemExit as exc:
            status = exc.code if isinstance(exc.code, int) else 1
        except BaseException:
            traceback.print_exc()
            status = 1
    results.append({"returncode": status, "stdout": out.getvalue(), "stderr": err.getvalue()})
json.dump(results, sys.stdout)
"""


@dataclass(frozen=True)
class Outcome:
    """What one `canplug COMMAND CONFIG` printed and returned."""

    returncode: int
    stdout: str
    stderr: str


def _argv(case: str, command: str) -> list[str]:
    return [command, str(CORPUS / case / "config.yaml"), *COMMANDS[command]]


def _run_isolated(key: tuple[str, str], cwd: Path) -> Outcome:
    result = subprocess.run([sys.executable, "-m", "canplug", *_argv(*key)], cwd=cwd,
                            capture_output=True, text=True, timeout=60, check=False)
    return Outcome(result.returncode, result.stdout, result.stderr)


def _run_batch(keys: list[tuple[str, str]], cwd: Path) -> list[Outcome]:
    jobs = json.dumps([_argv(*key) for key in keys])
    result = subprocess.run([sys.executable, "-c", _WORKER], input=jobs, cwd=cwd,
                            capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 0, f"the batch worker failed:\n{result.stderr}"
    return [Outcome(**r) for r in json.loads(result.stdout)]


@pytest.fixture(scope="module")
def cli_results(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
                ) -> dict[tuple[str, str], Outcome]:
    """The outcome of every selected (case, command)."""
    wanted = sorted({
        (item.callspec.params["case"], item.callspec.params["command"])
        for item in request.session.items
        if getattr(item, "originalname", None) == "test_cli_case"
    })
    cwd = tmp_path_factory.mktemp("bad_inputs_cwd")
    workers = max(2, os.cpu_count() or 1)
    if os.environ.get("CANPLUG_BAD_INPUTS_ISOLATED") == "1":
        with ThreadPoolExecutor(max_workers=2 * workers) as pool:
            return dict(zip(wanted, pool.map(lambda key: _run_isolated(key, cwd), wanted)))
    shares = [wanted[i::workers] for i in range(workers) if wanted[i::workers]]
    with ThreadPoolExecutor(max_workers=len(shares) or 1) as pool:
        batches = list(pool.map(lambda share: _run_batch(share, cwd), shares))
    return {key: outcome for share, batch in zip(shares, batches)
            for key, outcome in zip(share, batch, strict=True)}


@pytest.mark.parametrize("command", sorted(COMMANDS))
@pytest.mark.parametrize("case", CLI_CASES)
def test_cli_case(case: str, command: str,
                  cli_results: dict[tuple[str, str], Outcome]) -> None:
    result = cli_results[(case, command)]
    shown = result.stderr.replace(str(CORPUS / case), "{dir}")
    assert "Traceback" not in result.stderr, f"{case}: canplug {command} crashed:\n{shown}"
    assert result.returncode == 2, f"{case}: canplug {command} exited {result.returncode}:\n{shown}"
    lines = result.stderr.splitlines()
    errors = [line for line in lines if line.startswith("error: ")]
    assert len(errors) == 1, f"{case}: expected one 'error: ' line on stderr:\n{shown}"
    other = [line for line in lines if not line.startswith(("error: ", "warning: "))]
    assert not other, f"{case}: stderr lines that are neither error nor warning:\n{shown}"
    message = errors[0].removeprefix("error: ")
    assert_matches(case, message)
    assert_located(case, message)


# ---- plugin cases: the plugin loaded in-process as an entry point -------------


@pytest.fixture
def case_plugin(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> Iterator[EntryPoint]:
    """An entry point for the case's ``plugin.py``, importable while the test runs."""
    case: str = request.node.callspec.params["case"]
    monkeypatch.setattr(sys, "dont_write_bytecode", True)  # no __pycache__ in the corpus
    monkeypatch.syspath_prepend(str(CORPUS / case))
    sys.modules.pop(PLUGIN_MODULE, None)
    try:
        yield EntryPoint(name=PLUGIN_NAME, value=PLUGIN_MODULE, group=ENTRY_POINT_GROUP)
    finally:
        sys.modules.pop(PLUGIN_MODULE, None)


def _load(plugin: EntryPoint, *, strict: bool = False) -> Registry:
    installed = [ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name != PLUGIN_NAME]
    sys.modules.pop(PLUGIN_MODULE, None)  # import afresh, as a new process would
    return load_plugins(strict=strict, discovered=[*installed, plugin])


@pytest.mark.parametrize("case", PLUGIN_CASES)
def test_plugin_case(case: str, case_plugin: EntryPoint) -> None:
    registry = _load(case_plugin)
    if registry.failures:
        assert [f.plugin for f in registry.failures] == [PLUGIN_NAME], registry.failures
        text = "; ".join(str(f) for f in registry.failures)
        assert "\n" not in text, f"{case}: the plugin failure is not one line:\n{text}"
        assert_matches(case, text)
        with pytest.raises(PluginError) as info:
            _load(case_plugin, strict=True)
        assert str(info.value) == text
        return
    assert "acme_servo" in registry.device_types, registry.plugins
    with pytest.raises(ConfigError) as err:
        load_system(CORPUS / case / "config.yaml", registry.device_types)
    message = str(err.value)
    assert_matches(case, message)
    assert_located(case, message)
