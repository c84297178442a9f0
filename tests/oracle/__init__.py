"""The oracle: an independent decoder every value the engine reports is
tested against (see ``tests/test_oracle.py`` and ``docs/reliability.md, "Every value against an oracle"``).

- :mod:`oracle.catalog`: the device types under test, built from the bundled
  plugins' modules and the tutorial's files, whatever plugins are installed;
- :mod:`oracle.model`: the oracle itself (cantools on each device's own DBC
  and signal ranges, routing by the device type's addressing, the plugin's
  ``convert_feedback``, faults with their confirmation);
- :mod:`oracle.harness`: a drawn scenario run on canplug's simulator under a
  fake clock, every frame the simulated devices send recorded, and every
  value of every cycle compared with the oracle;
- :mod:`oracle.strategies`: the hypothesis strategies that draw scenarios;
- :mod:`oracle.recorded`: a recorded run through canplug's offline decode
  path and replay, against the oracle and the live run;
- :mod:`oracle.probe`: device types nobody here wrote (an RMD-X-like drive,
  a fixed-id 29-bit sensor), with their simulator models.

Run as ``pytest tests/test_oracle*.py``; a failure prints the engine's and
the oracle's values, the frame they came from, and the configuration as YAML
(``canplug run`` can run it: ``simulate: true``).
"""
