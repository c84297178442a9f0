"""How long the ``canplug`` command takes to start, per install: the base
install (``pip install .``) and the dev install (``pip install ".[dev]"``),
each in a virtual environment of its own, measured in one run, the commands
interleaved between them:

- ``canplug --version``  (the CLI's own start),
- ``canplug plugins``    (plugin discovery: every installed device type),
- ``canplug check examples/arm4.yaml`` (a whole config checked: plugins,
  DBCs, codecs, the simulator's side built).

The baseline is ``python -c pass`` in the same environment (the
interpreter's own start). Each figure is the median wall time of
``--repeat`` runs; the last line is a JSON summary. With ``--importtime``,
the ten slowest imports of ``check`` (``python -X importtime``) per install.

    python benchmarks/startup.py [--repeat 15] [--keep DIR] [--reuse DIR] [--importtime]

``--keep DIR`` keeps the two environments in DIR; ``--reuse DIR`` measures
environments kept before (no install).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
INSTALLS = {"base": ".", "dev": ".[dev]"}
COMMANDS = {
    "python -c pass": ["python", "-c", "pass"],
    "canplug --version": ["canplug", "--version"],
    "canplug plugins": ["canplug", "plugins"],
    "canplug check arm4": ["canplug", "check", str(ROOT / "examples" / "arm4.yaml")],
}


def _make(where: Path, extra: str) -> Path:
    subprocess.run([sys.executable, "-m", "venv", str(where)], check=True)
    pip = where / "bin" / "pip"
    subprocess.run([str(pip), "install", "--quiet", "--upgrade", "pip"], check=True)
    subprocess.run([str(pip), "install", "--quiet", extra], cwd=ROOT, check=True)
    return where


def _time(env: Path, argv: list[str]) -> float:
    exe = str(env / "bin" / argv[0])
    start = time.perf_counter()
    subprocess.run([exe, *argv[1:]], cwd=tempfile.gettempdir(), stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL, check=False,
                   env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"})
    return time.perf_counter() - start


def _slowest_imports(env: Path) -> list[tuple[str, float]]:
    out = subprocess.run([str(env / "bin" / "python"), "-X", "importtime", "-m", "canplug", "check",
                          str(ROOT / "examples" / "arm4.yaml")], capture_output=True, text=True,
                         check=False).stderr
    rows = []
    for line in out.splitlines():
        if not line.startswith("import time:") or "|" not in line:
            continue
        _, cumulative, name = (part.strip() for part in line.removeprefix("import time:").split("|"))
        if cumulative.isdigit() and name and not name.startswith(" "):
            rows.append((name, int(cumulative) / 1e6))
    tops = [(name, s) for name, s in rows if "." not in name]  # top-level packages
    return sorted(tops, key=lambda r: -r[1])[:10]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=15)
    parser.add_argument("--keep", type=Path)
    parser.add_argument("--reuse", type=Path)
    parser.add_argument("--importtime", action="store_true")
    args = parser.parse_args()
    holder = tempfile.TemporaryDirectory() if args.keep is None and args.reuse is None else None
    base = args.reuse or args.keep or Path(holder.name if holder else ".")
    envs = {}
    for name, extra in INSTALLS.items():
        where = base / name
        envs[name] = where if args.reuse else _make(where, extra)
    version = subprocess.run([str(envs["base"] / "bin" / "canplug"), "--version"], capture_output=True,
                             text=True, check=False).stdout.strip()
    print(f"measured: {version} from {ROOT}, python {sys.version.split()[0]}, "
          f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}")
    samples: dict[tuple[str, str], list[float]] = {(e, c): [] for e in envs for c in COMMANDS}
    for _ in range(args.repeat):  # interleaved: a noisy second falls on every figure alike
        for command, argv in COMMANDS.items():
            for env_name, env in envs.items():
                samples[(env_name, command)].append(_time(env, argv))
    medians = {key: statistics.median(values) for key, values in samples.items()}
    print(f"{'command':<22} {'base s':>8} {'dev s':>8} {'dev - base':>11}")
    for command in COMMANDS:
        b, d = medians[("base", command)], medians[("dev", command)]
        print(f"{command:<22} {b:8.3f} {d:8.3f} {d - b:+11.3f}")
    if args.importtime:
        for env_name, env in envs.items():
            print(f"slowest top-level imports of check ({env_name}):",
                  ", ".join(f"{n} {s:.3f}" for n, s in _slowest_imports(env)))
    print(json.dumps({"repeat": args.repeat, "load": os.getloadavg()[0],
                      "median_s": {f"{e}: {c}": round(v, 4) for (e, c), v in medians.items()}}))
    if holder is not None:
        holder.cleanup()


if __name__ == "__main__":
    main()
