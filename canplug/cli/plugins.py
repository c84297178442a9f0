"""``canplug plugins``: the installed plugins, their device types and simulators."""

from __future__ import annotations

import argparse
import json
from typing import TYPE_CHECKING

from canplug.cli.output import EXIT_OK, escape
from canplug.cli.signals import Signals

if TYPE_CHECKING:  # imported when a command runs: a signal during the imports ends quietly
    from canplug.plugins import Registry

__all__ = ["NAME", "configure", "run"]

NAME = "plugins"


def configure(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    """Add the ``plugins`` command to ``sub``."""
    parser = sub.add_parser("plugins", help="list installed plugins and device types",
                            description="List the installed plugins, their device types (with "
                                        "their roles) and simulator models.")
    parser.add_argument("--json", action="store_true")
    return parser


def run(args: argparse.Namespace, registry: Registry, signals: Signals) -> int:
    """List ``registry``'s plugins, as a table or ``--json``: every device type
    checked against its DBC first (a broken one is a failure of its plugin)."""
    registry.check_pending()
    rows = [{"plugin": p.plugin, "distribution": p.distribution, "device_types": list(p.device_types),
             **({"sim_models": list(p.sim_models)} if p.sim_models else {})}
            for p in registry.plugins]
    if args.json:
        print(json.dumps(rows))
        return EXIT_OK
    for row in rows:
        print(escape(f"{row['plugin']} ({row['distribution']})"))
        for name in row["device_types"]:
            spec = registry.device_types[name].spec
            print(escape(f"  {name:<24} {spec.description}"))
            print(escape(f"  {'':<24} {spec.summary}"))
        for model in row.get("sim_models", []):
            print(escape(f"  simulator model {model}"))
    for failure in registry.failures:
        print(escape(f"{failure.plugin} ({failure.distribution}): FAILED: {failure.error}"))
    return EXIT_OK
