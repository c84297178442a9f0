"""The mutation score of canplug's run-time core: plausible bugs planted one
at a time (a comparison turned, a clamp dropped, a check skipped, an
off-by-one), each in canplug as installed (non-editable) in a virtual
environment of the script's own, and the tests that cover that module run
against it. A mutant the tests fail on is *killed*; one
they pass is a *survivor*: a bug the suite would let through.

    python scripts/mutation_score.py [--only ID,...] [--list] [--json] [--venv DIR]

``--venv DIR`` makes (or reuses) the environment in DIR; by default a
temporary one, made with the README's install (``pip install ".[dev]"``).

Run on demand (it takes minutes, not part of ``pytest``); the score and the
survivors are kept in docs/reliability.md. Each mutant's original text must
occur exactly once in its file: when the code moves, the script says which
mutant to update rather than plant nothing. The unmutated copy runs the
tests first, so a red baseline is not counted as kills.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Mutant:
    """One planted bug: ``old`` replaced by ``new`` in ``file`` (relative to
    ``canplug/``), judged by the test files ``tests``."""

    id: str
    file: str
    old: str
    new: str
    what: str
    tests: tuple[str, ...]


_DEVICE_TESTS = ("tests/test_values.py", "tests/test_roles.py", "tests/test_policies.py",
                 "tests/test_mutation_gaps.py", "tests/test_isolation.py", "tests/test_oracle.py",
                 "tests/test_oracle_probe.py")
_CODEC_TESTS = ("tests/test_codegen.py", "tests/test_codegen_edges.py", "tests/test_dbc.py",
                "tests/test_mutation_gaps.py", "tests/test_values.py")
_BUS_TESTS = ("tests/test_bus.py", "tests/test_values.py", "tests/test_policies.py",
              "tests/test_mutation_gaps.py", "tests/test_oracle.py")
_HEALTH_TESTS = ("tests/test_health.py", "tests/test_policies.py")

MUTANTS: tuple[Mutant, ...] = (
    # ---- codec ------------------------------------------------------------------------------
    Mutant("to_raw-upper-clamp", "signal_codec.py",
           "if value < self.minimum or value > self.maximum:", "if value < self.minimum:",
           "SignalCodec.to_raw: no clamp above the maximum", _CODEC_TESTS),
    Mutant("to_raw-lower-clamp", "signal_codec.py",
           "if value < self.minimum or value > self.maximum:", "if value > self.maximum:",
           "SignalCodec.to_raw: no clamp below the minimum", _CODEC_TESTS),
    Mutant("to_raw-field-clamp", "signal_codec.py",
           "        if raw > self.raw_high:\n            return int(self.raw_high), True",
           "        if raw > self.raw_high + 1:\n            return int(self.raw_high), True",
           "SignalCodec.to_raw: a raw value one beyond the bit field let through", _CODEC_TESTS),
    Mutant("from_raw-sign", "signal_codec.py", "        if raw & self.sign_bit:\n            raw -= 1 << self.length",
           "        if raw & self.sign_bit and raw > self.sign_bit:\n            raw -= 1 << self.length",
           "SignalCodec.from_raw: the most negative value read as positive", _CODEC_TESTS),
    Mutant("rounding-truncates", "signal_codec.py", "        return round((value - self.offset) / self.scale)",
           "        return int((value - self.offset) / self.scale)",
           "SignalCodec: truncation instead of rounding to nearest", _CODEC_TESTS),
    Mutant("carries-any-branch", "codec.py", "            if chosen is None:\n                return False",
           "            if chosen is None:\n                return True",
           "MessageCodec.carries: a signal of one branch held by every frame", _CODEC_TESTS),
    Mutant("raw-keys-pair", "codec.py", "            return lambda data: (first(data), second(data))",
           "            return lambda data: first(data)",
           "MessageCodec.raw_keys: the second signal ignored", _BUS_TESTS),
    # ---- device -----------------------------------------------------------------------------
    Mutant("match-any-all", "device.py",
           "if stream.match and any(signals.get(k) != v for k, v in stream.match.items()):",
           "if stream.match and all(signals.get(k) != v for k, v in stream.match.items()):",
           "Device: a frame equal to a stream's match in one signal of two taken", _DEVICE_TESTS),
    Mutant("duplicate-by-stamp", "device.py",
           "elif stamp == previous[0] and data == previous[1]:", "elif stamp == previous[0]:",
           "Device: a new frame with the previous one's stamp dropped as a duplicate", _DEVICE_TESTS),
    Mutant("out-of-order-equal", "device.py", "                if stamp < previous[0]:",
           "                if stamp <= previous[0]:",
           "Device: a frame stamped like the previous one taken as out of order", _DEVICE_TESTS),
    Mutant("non-finite-taken", "device.py", "                if not isfinite(value):\n                    self.malformed += 1",
           "                if False:\n                    self.malformed += 1",
           "Device: a NaN or infinite float signal taken as feedback", _DEVICE_TESTS),
    Mutant("zero-policy-off", "device.py", '            zero = degraded and self.on_stale == "zero"',
           "            zero = False", "Device: on_stale zero sends the controller's command", _DEVICE_TESTS),
    Mutant("fault-frames-one", "device.py",
           "                    observe_faults(signals, streams, 1 + skipped)",
           "                    observe_faults(signals, streams, 1)",
           "Device: a coalesced frame not counted toward a fault's confirmation", _DEVICE_TESTS),
    Mutant("fault-raw-scaled", "device.py",
           "int(value) if monitor.unscaled else monitor.raw(value), frames):",
           "int(value), frames):",
           "FaultMonitor: a scaled fault code taken as its physical value", _DEVICE_TESTS),
    Mutant("fault-confirm-early", "fault_monitor.py", "        if self._run < self.confirm or raw == self.value:",
           "        if self._run < self.confirm - 1 or raw == self.value:",
           "FaultMonitor: a fault confirmed one frame early", _DEVICE_TESTS),
    Mutant("ok-codes-ignored", "fault_monitor.py", "        if raw not in self.ok_codes:  # a new fault",
           "        if raw != 0:  # a new fault", "FaultMonitor: ok_codes ignored", _DEVICE_TESTS),
    Mutant("missed-never", "device_parts.py", "        if verdict is MISSED:\n            freshness.on_missed()",
           "        if False:\n            freshness.on_missed()",
           "RxStream: a reply that never came not counted as missed", _DEVICE_TESTS),
    Mutant("withdraw-keeps-debt", "device_parts.py", "                del pending[index]\n                return True",
           "                return True",
           "RxStream.withdraw: a frame not sent still owes its reply", ("tests/test_unsent.py",)),
    # ---- routing and the bus ------------------------------------------------------------------
    Mutant("router-first-codec", "routing.py", "        return handler(msg, now_ns, skipped) if skipped else handler(msg, now_ns)",
           "        return next(iter(by_node.values()))(msg, now_ns) if skipped else handler(msg, now_ns)",
           "payload router: a coalesced frame handed to the first node", _BUS_TESTS),
    Mutant("coalesce-no-kind", "routing.py", "            coalesce = _pair_key(node_key, kind_key)",
           "            coalesce = node_key",
           "routing: frames of different streams on one shared id coalesced together", _BUS_TESTS),
    Mutant("flush-never", "bus.py", "        if kept[2] != token:", "        if False:",
           "CanBus: a frame whose fault bits changed coalesced away", _BUS_TESTS),
    Mutant("coalesced-uncounted", "bus.py", "        self.counters.coalesced += 1\n        stamp, before",
           "        stamp, before", "CanBus: a coalesced frame not counted", _BUS_TESTS),
    Mutant("drain-ignores-budget", "bus.py", "                if clock.now_ns() - start >= time_budget_ns:",
           "                if clock.now_ns() - start >= 10 * time_budget_ns:",
           "CanBus.poll_rx: the time budget ten times too long", ("tests/test_bus.py",)),
    # ---- pacing, watchdog, wire ids, scheduling -----------------------------------------------
    Mutant("pacing-from-start-only", "executor.py", "                due = max(start + index * delay, ready + delay) if index else start",
           "                due = start + index * delay if index else start",
           "FrameExecutor: frames closer than the delay after a late one", ("tests/test_pacing.py", "tests/test_executor.py")),
    Mutant("deadline-ignored", "executor.py", "                if deadline is not None and (due > deadline or clock.now_ns() > deadline):",
           "                if deadline is not None and clock.now_ns() > deadline + 10**9:",
           "FrameExecutor: frames due past the plan's deadline still sent", ("tests/test_executor.py", "tests/test_pacing.py", "tests/test_unsent.py")),
    Mutant("watchdog-late", "watchdog.py", "now_ns - self.last_write_ns <= self.timeout_ns:",
           "now_ns - self.last_write_ns <= 2 * self.timeout_ns:",
           "CommandWatchdog: fires at twice its timeout", ("tests/test_policies.py",)),
    Mutant("wire-collision-missed", "wire_ids.py", "            elif shared is None or other.share_key != shared:",
           "            elif shared is None and other.share_key is not None:",
           "check_wire_ids: two devices on one wire id accepted", ("tests/test_config.py", "tests/test_roles.py")),
    Mutant("duplicate-node-missed", "wire_ids.py", "                if first is not None:\n                    raise ConfigError(",
           "                if first is not None and first == device.name:\n                    raise ConfigError(",
           "check_wire_ids: one payload node id twice accepted",
           ("tests/test_config.py", "tests/test_values.py", "tests/test_mutation_gaps.py")),
    Mutant("divider-ignored", "tx_scheduler.py",
           "                divider = max(device_divider, divider_of(loop_rate_hz, command.rate_hz))",
           "                divider = device_divider",
           "TxScheduler: a command's rate_hz ignored",
           ("tests/test_roles.py", "tests/test_system.py", "tests/test_pacing.py",
            "tests/test_mutation_gaps.py")),
    # ---- freshness ---------------------------------------------------------------------------
    Mutant("stale-late", "freshness.py", "        elif age > self.stale_timeout_ns or too_late or (",
           "        elif age > 2 * self.stale_timeout_ns or too_late or (",
           "Freshness: stale at twice the stale timeout", _HEALTH_TESTS),
    Mutant("max-missed-off-by-one", "freshness.py", "            self.max_missed is not None and missed >= self.max_missed",
           "            self.max_missed is not None and missed > self.max_missed",
           "Freshness: stale one missed reply late", _HEALTH_TESTS),
    Mutant("recover-early", "freshness.py", "            if self._good_run < self.recover_after:",
           "            if self._good_run < self.recover_after - 1:",
           "Freshness: recovers one good frame early", _HEALTH_TESTS),
)


def _run_tests(python: Path, tests: tuple[str, ...], timeout_s: float) -> tuple[bool, float]:
    """Whether ``tests`` pass against the environment of ``python``, and how long they took."""
    start = time.perf_counter()
    try:
        # the environment's pytest script, not `python -m pytest`: that would put the
        # checkout first on sys.path, and the tests would import its unmutated canplug
        result = subprocess.run([str(python.parent / "pytest"), "-x", "-q", "-p", "no:cacheprovider",
                                 *tests], cwd=ROOT, capture_output=True, text=True,
                                timeout=timeout_s, check=False,
                                env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"})
    except subprocess.TimeoutExpired:
        return False, time.perf_counter() - start  # a mutant that hangs the tests is caught
    return result.returncode == 0, time.perf_counter() - start


def _environment(where: Path) -> tuple[Path, Path]:
    """The python of a virtual environment with canplug installed non-editable
    in ``where`` (made when absent), and the installed package's folder."""
    python = where / "bin" / "python"
    if not python.exists():
        subprocess.run([sys.executable, "-m", "venv", str(where)], check=True)
        subprocess.run([str(python), "-m", "pip", "install", "--quiet", ".[dev]"], cwd=ROOT,
                       check=True)
    else:  # the checkout as it is now, not as it was when the environment was made
        subprocess.run([str(python), "-m", "pip", "install", "--quiet", "--no-deps",
                        "--force-reinstall", "."], cwd=ROOT, check=True)
    shutil.rmtree(ROOT / "build", ignore_errors=True)  # setuptools' in-tree build dir
    package = Path(subprocess.run([str(python), "-c", "import canplug, os; "
                                   "print(os.path.dirname(canplug.__file__))"], cwd=tempfile.gettempdir(),
                                  capture_output=True, text=True, check=True).stdout.strip())
    if ROOT in package.parents:
        raise SystemExit(f"{where}: canplug is installed editable ({package}): the mutants would "
                         f"be planted in the checkout; expected a non-editable install")
    return python, package


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", help="comma-separated mutant ids")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    parser.add_argument("--json", action="store_true", help="a JSON summary as the last line")
    parser.add_argument("--timeout", type=float, default=600.0, help="per mutant, s")
    parser.add_argument("--venv", type=Path, help="the environment to plant in (made if absent)")
    args = parser.parse_args()
    mutants = MUTANTS
    if args.only:
        wanted = set(args.only.split(","))
        mutants = tuple(m for m in MUTANTS if m.id in wanted)
    if args.list:
        for m in mutants:
            print(f"{m.id:<24} canplug/{m.file:<18} {m.what}")
        return
    holder = None if args.venv else tempfile.TemporaryDirectory(prefix="canplug-mutants-")
    where = args.venv if args.venv else Path(holder.name if holder else ".") / "venv"
    try:
        _score(mutants, *_environment(where), args.timeout, args.json)
    finally:
        if holder is not None:
            holder.cleanup()


def _score(mutants: tuple[Mutant, ...], python: Path, package: Path, timeout_s: float,
           as_json: bool) -> None:
    for m in mutants:
        text = (package / m.file).read_text(encoding="utf-8")
        if text.count(m.old) != 1:
            raise SystemExit(f"mutant {m.id}: its original text occurs {text.count(m.old)} times "
                             f"in canplug/{m.file}, expected once: update the mutant")
    # a canary first: canplug broken at import must fail the tests, or they do not
    # test the environment's canplug and every mutant would survive
    init = package / "__init__.py"
    original = init.read_text(encoding="utf-8")
    init.write_text(original + "\nraise ImportError('mutation canary')\n", encoding="utf-8")
    try:
        alive, _ = _run_tests(python, ("tests/test_public_api.py",), timeout_s)
    finally:
        init.write_text(original, encoding="utf-8")
    if alive:
        raise SystemExit("the canary survived: the tests do not import the environment's canplug")
    baseline = sorted({t for m in mutants for t in m.tests})
    ok, took = _run_tests(python, tuple(baseline), timeout_s * 2)
    if not ok:
        raise SystemExit(f"the tests fail without a mutant ({took:.0f} s): {' '.join(baseline)}")
    print(f"baseline: {len(baseline)} test files pass unmutated ({took:.0f} s); "
          f"{len(mutants)} mutants of canplug's run-time core")
    killed: list[str] = []
    survived: list[Mutant] = []
    for m in mutants:
        path = package / m.file
        original = path.read_text(encoding="utf-8")
        path.write_text(original.replace(m.old, m.new, 1), encoding="utf-8")
        try:
            passed, took = _run_tests(python, m.tests, timeout_s)
        finally:
            path.write_text(original, encoding="utf-8")
        (survived.append(m) if passed else killed.append(m.id))
        print(f"{'SURVIVED' if passed else 'killed  '} {m.id:<24} {took:6.1f} s  {m.what}",
              flush=True)
    score = len(killed) / len(mutants) if mutants else 1.0
    print(f"mutation score: {len(killed)} of {len(mutants)} killed ({score:.0%})")
    for m in survived:
        print(f"  survivor {m.id}: {m.what} (canplug/{m.file}; tests {' '.join(m.tests)})")
    if as_json:
        print(json.dumps({"killed": len(killed), "mutants": len(mutants), "score": score,
                          "survivors": [m.id for m in survived]}))


if __name__ == "__main__":
    main()
