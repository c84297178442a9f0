"""The oracle: an independent decoder every value the engine reports is
tested against (see ``tests/test_oracle.py`` and ``docs/oracle-draft.md``).

- :mod:`oracle.catalog`: the device types under test, built from the bundled
  plugins' modules and the tutorial's files, whatever plugins are installed;
- :mod:`oracle.model`: the oracle itself (cantools on each device's own DBC
  and signal ranges, routing by the device type's addressing, the plugin's
  ``convert_feedback``, faults with their confirmation);
- :mod:`oracle.harness`: a drawn scenario run on canplug's simulator under a
  fake clock, every frame the simulated devices send recorded, and every
  value of every cycle compared with the oracle;
- :mod:`oracle.strategies`: the hypothesis strategies that draw scenarios.
"""
