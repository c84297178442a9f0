"""The bad-input corpus (``tests/bad_inputs/``): every case must be refused
with one error line naming the file and the place, never a traceback.

The conventions (what ``expected.txt`` holds, what is checked) are in
``tests/bad_inputs/README.md``. CLI cases run ``canplug check`` and
``canplug run`` (batched in a few worker processes, see below); plugin cases
load ``plugin.py`` in-process.

No case may hang or eat the machine: each runs under a time limit
(:data:`CASE_TIMEOUT_S`) and an address-space cap (:data:`CASE_MEMORY_BYTES`,
``RLIMIT_AS``), and one that breaks either fails with a message saying so.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import re
import resource
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from types import FrameType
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
WHOLE_FILE = {"05_empty_file", "06_only_comments", "92_config_is_a_directory",
              "100_config_is_dev_zero", "101_config_is_dev_null"}

CASE_TIMEOUT_S = 5.0
"""Longest one case may take (a bad input is refused in milliseconds)."""
CASE_MEMORY_BYTES = 2 * 1024**3
"""Address space one case may use beyond what its process holds before it
(``RLIMIT_AS``): a few times what a check needs."""
STARTUP_TIMEOUT_S = 60.0
"""Allowance for a worker's interpreter start and imports, on a busy machine."""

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
    """``message`` names the configuration file, then a line or a key path;
    or, when the mistake is in a device-type file of the case (``*.yaml``
    beside the configuration, named by its ``device_types``), that file, its
    line and the key there."""
    config = re.escape(str(CORPUS / case / "config.yaml"))
    if case in WHOLE_FILE:
        assert re.match(rf"{config}: ", message), message
        return
    type_file = re.escape(str(CORPUS / case)) + r"/(?!config\.yaml)[a-z0-9_]+\.yaml"
    assert re.match(rf"{config}(?::\d+: |: {_KEY_PATH}: )", message) or re.match(
        rf"{type_file}:\d+: {_KEY_PATH}: ", message), (
        f"{case}: expected 'FILE:LINE: ' or 'FILE: KEY.PATH: ' at the start, found {message!r}"
    )


# ---- the corpus itself --------------------------------------------------------


def test_corpus_is_complete() -> None:
    assert len(CASES) >= 30
    assert (CORPUS / "README.md").is_file()
    for case in CASES:
        assert re.fullmatch(r"\d{2,3}_[a-z0-9_]+", case), case
        config = CORPUS / case / "config.yaml"
        assert config.exists() or config.is_symlink(), case
        expected_pattern(case)  # one line, and a valid pattern
    assert WHOLE_FILE <= set(CLI_CASES)
    numbers = [int(case.split("_", 1)[0]) for case in CASES]
    assert len(set(numbers)) == len(CASES), "case numbers must be unique"


# ---- CLI cases: canplug check / canplug run ----------------------------------
#
# By default the commands run batched: a few worker processes (started like
# `python -m canplug`, in an empty working directory) each call
# canplug.cli.main() for a share of the (case, command) pairs, with stdout and
# stderr captured per call, and an escaping exception rendered as the
# interpreter would (a traceback, status 1). One interpreter start-up costs
# about as much as 50 checks. CANPLUG_BAD_INPUTS_ISOLATED=1 runs one
# `python -m canplug` process per pair instead (slower, the exact contract).

#
# Each worker caps its address space (RLIMIT_AS) before it imports anything,
# and gives each pair CASE_TIMEOUT_S (SIGALRM: a Python-level hang ends with a
# traceback saying where). It writes one JSON line per pair as soon as the
# pair is done; a pair whose line does not come in time (a hang in C code,
# where no signal handler runs) gets the worker killed, a timeout outcome, and
# a fresh worker for the pairs after it.

_LIMITS = r"""
import resource, sys
def _vm_bytes():
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0
_cap = _vm_bytes() + int(sys.argv[1])
_soft, _hard = resource.getrlimit(resource.RLIMIT_AS)
if _hard == resource.RLIM_INFINITY or _cap < _hard:
    resource.setrlimit(resource.RLIMIT_AS, (_cap, _hard))
"""

_WORKER = _LIMITS + r"""
import contextlib, io, json, os, signal, traceback
# The answers go out on a descriptor of their own: whatever a case writes to
# file descriptor 1 itself (a display process it starts, a library) lands on
# stderr and cannot break a JSON line.
answers = os.fdopen(os.dup(1), "w")
os.dup2(2, 1)
class CaseTimeout(BaseException):
    pass
def _expire(signum, frame):
    raise CaseTimeout(f"the case took more than {sys.argv[2]} s")
signal.signal(signal.SIGALRM, _expire)
from canplug.cli import main
for argv in json.loads(sys.stdin.readline()):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        signal.setitimer(signal.ITIMER_REAL, float(sys.argv[2]))
        try:
            status = main(argv)
        except SystemExit as exc:
            status = exc.code if isinstance(exc.code, int) else 1
        except BaseException:
            traceback.print_exc()
            status = 1
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
    answers.write(json.dumps({"returncode": status, "stdout": out.getvalue(),
                              "stderr": err.getvalue()}) + "\n")
    answers.flush()
"""

_ISOLATED = _LIMITS + r"""
import runpy
sys.argv = ["canplug", *sys.argv[3:]]
runpy.run_module("canplug", run_name="__main__", alter_sys=True)
"""


@dataclass(frozen=True)
class Outcome:
    """What one `canplug COMMAND CONFIG` printed and returned."""

    returncode: int
    stdout: str
    stderr: str


def _argv(case: str, command: str) -> list[str]:
    return [command, str(CORPUS / case / "config.yaml"), *COMMANDS[command]]


def _timed_out(what: str) -> Outcome:
    return Outcome(-signal.SIGKILL, "", f"TIMEOUT: {what} took more than {CASE_TIMEOUT_S} s; killed")


def _limits_args() -> list[str]:
    return [str(CASE_MEMORY_BYTES), str(CASE_TIMEOUT_S)]


def _run_isolated(key: tuple[str, str], cwd: Path) -> Outcome:
    try:
        result = subprocess.run([sys.executable, "-c", _ISOLATED, *_limits_args(), *_argv(*key)],
                                cwd=cwd, capture_output=True, text=True, check=False,
                                timeout=STARTUP_TIMEOUT_S + CASE_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return _timed_out(f"canplug {key[1]} {key[0]}")
    return Outcome(result.returncode, result.stdout, result.stderr)


def _run_batch(keys: list[tuple[str, str]], cwd: Path) -> list[Outcome]:
    """Run ``keys`` in worker processes, one after another; a pair that
    does not answer in time costs its worker, and the rest go to a new one."""
    outcomes: list[Outcome] = []
    while len(outcomes) < len(keys):
        outcomes.extend(_run_worker(keys[len(outcomes):], cwd))
    return outcomes


def _run_worker(keys: list[tuple[str, str]], cwd: Path) -> list[Outcome]:
    """Outcomes of a prefix of ``keys``: all of them, unless one hangs or its
    worker dies, whose outcome then ends the list."""
    worker = subprocess.Popen([sys.executable, "-c", _WORKER, *_limits_args()], cwd=cwd,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    stdin, stdout, stderr = worker.stdin, worker.stdout, worker.stderr
    assert stdin is not None and stdout is not None and stderr is not None
    lines: queue.Queue[str | None] = queue.Queue()

    def read_lines() -> None:
        for line in stdout:
            lines.put(line)
        lines.put(None)  # the worker is gone

    errors: list[str] = []
    readers = [threading.Thread(target=read_lines, daemon=True),
               threading.Thread(target=lambda: errors.append(stderr.read()), daemon=True)]
    for reader in readers:
        reader.start()
    stdin.write(json.dumps([_argv(*key) for key in keys]) + "\n")
    stdin.close()
    outcomes: list[Outcome] = []
    try:
        for index, key in enumerate(keys):
            # The worker's own alarm ends a Python-level hang at CASE_TIMEOUT_S; this
            # deadline (twice that, plus start-up for the first) catches one in C code.
            wait = 2 * CASE_TIMEOUT_S + (STARTUP_TIMEOUT_S if index == 0 else 0)
            try:
                line = lines.get(timeout=wait)
            except queue.Empty:
                outcomes.append(_timed_out(f"canplug {key[1]} {key[0]}"))
                break
            if line is None:
                worker.wait()
                for reader in readers:
                    reader.join(timeout=5)
                outcomes.append(Outcome(worker.returncode or 1, "",
                                        f"the worker died (status {worker.returncode}):\n"
                                        + "".join(errors)))
                break
            outcomes.append(Outcome(**json.loads(line)))
    finally:
        worker.kill()
        worker.wait()
        stdout.close()
        stderr.close()
    return outcomes


def _vm_bytes() -> int:
    """This process's address space, bytes (VmSize)."""
    with open("/proc/self/status", encoding="ascii") as status:
        for line in status:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0


@contextlib.contextmanager
def case_limits(case: str) -> Iterator[None]:
    """:data:`CASE_TIMEOUT_S` and :data:`CASE_MEMORY_BYTES` (beyond what the
    process holds now) for a case run in this process."""

    def expire(signum: int, frame: FrameType | None) -> None:
        raise TimeoutError(f"{case}: the case took more than {CASE_TIMEOUT_S} s")

    previous = signal.signal(signal.SIGALRM, expire)
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    cap = _vm_bytes() + CASE_MEMORY_BYTES
    if hard == resource.RLIM_INFINITY or cap < hard:
        resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    signal.setitimer(signal.ITIMER_REAL, CASE_TIMEOUT_S)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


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


def test_a_pair_that_hangs_or_eats_memory_fails_and_the_rest_still_run(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """The harness itself: a worker hung where no signal handler runs is
    killed and replaced, a runaway allocation meets the address-space cap."""
    fake = _LIMITS + r"""
import json, time
for argv in json.loads(sys.stdin.readline()):
    status = 0
    if argv[0] == "hang":
        time.sleep(3600)
    if argv[0] == "eat":
        try:
            bytearray(8 * 1024**3)
        except MemoryError:
            status = 99
    print(json.dumps({"returncode": status, "stdout": "", "stderr": argv[0]}), flush=True)
"""
    monkeypatch.setattr(sys.modules[__name__], "_WORKER", fake)
    monkeypatch.setattr(sys.modules[__name__], "CASE_TIMEOUT_S", 0.5)
    monkeypatch.setitem(COMMANDS, "hang", ())
    monkeypatch.setitem(COMMANDS, "eat", ())
    monkeypatch.setitem(COMMANDS, "ok", ())
    keys = [("a", "ok"), ("b", "hang"), ("c", "eat"), ("d", "ok")]
    outcomes = _run_batch(keys, tmp_path)
    assert [o.returncode for o in outcomes] == [0, -signal.SIGKILL, 99, 0], outcomes
    assert outcomes[1].stderr.startswith("TIMEOUT: canplug hang b took more than 0.5 s")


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
    with case_limits(case):
        _check_plugin_case(case, case_plugin)


def _check_plugin_case(case: str, case_plugin: EntryPoint) -> None:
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
