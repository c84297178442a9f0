"""What a benchmark measured: which canplug (a benchmark run as a script
imports whatever ``canplug`` the environment installed, which need not be the
checkout it sits in) and the versions that shape the figures."""

from __future__ import annotations

import os
import platform
from importlib import metadata
from pathlib import Path

import canplug


def provenance() -> str:
    """One line: canplug's version and where it was imported from, python-can,
    cantools, Python and the CPU count."""
    where = Path(canplug.__file__).resolve().parent.parent
    versions = ", ".join(f"{name} {metadata.version(name)}" for name in ("python-can", "cantools"))
    return (f"canplug {metadata.version('canplug')} from {where}; {versions}; "
            f"Python {platform.python_version()}; {os.cpu_count()} CPUs")
