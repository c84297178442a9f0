"""DBC files of canplug's bundled device plugins, installed as package data."""

from __future__ import annotations

from importlib.resources import as_file, files
from pathlib import Path

__all__ = ["dbc_path"]


def dbc_path(name: str) -> Path:
    """Return the file-system path of the bundled DBC file ``name``."""
    resource = files(__name__) / name
    with as_file(resource) as path:  # a real file for a normal (non-zip) install
        return Path(path)
