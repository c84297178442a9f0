"""``python -m canplug`` runs the command line."""

from canplug.cli import entry_point

entry_point()
