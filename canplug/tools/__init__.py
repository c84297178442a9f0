"""The tools wing: what runs beside the engine rather than in it, offline
or around a run: ``tune`` (the article's tuning procedure), ``replay`` (a
recording through the engine), ``wire_map`` (what each frame of a recording
is), ``export_dbc``, ``plot`` and ``scan``. The run-time modules never import
from here."""
