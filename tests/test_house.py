"""The house keeps its shape (docs/architecture.md): the layers as
import-linter checks them, a run-time path that loads no pydantic, pluggy,
cantools or yaml, plugins that import only canplug's public face, and
simulators loaded only when something is simulated."""

from __future__ import annotations

import ast
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
RUN_TIME = ["canplug.bus", "canplug.device", "canplug.routing", "canplug.executor",
            "canplug.tx_scheduler", "canplug.watchdog", "canplug.freshness", "canplug.fault_monitor",
            "canplug.codegen", "canplug.device_parts"]
PUBLIC_FACE = {"canplug", "canplug.sim"}


def _loaded_after(statement: str) -> set[str]:
    """The top-level modules loaded by ``statement`` in a fresh interpreter."""
    code = f"import sys\n{statement}\nimport json\nprint(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}})))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         timeout=60)
    return set(json.loads(out.stdout))


def test_the_run_time_path_loads_no_pydantic_pluggy_or_cantools() -> None:
    """What runs per frame is plain code: importing it loads none of the
    build-time libraries (yaml is left out: python-can itself may load it,
    through a log-format backend)."""
    loaded = _loaded_after("\n".join(f"import {m}" for m in RUN_TIME))
    assert loaded.isdisjoint({"pydantic", "pluggy", "cantools"}), loaded & {"pydantic", "pluggy", "cantools"}


def test_import_canplug_is_light() -> None:
    loaded = _loaded_after("import canplug")
    assert loaded.isdisjoint({"can", "pydantic", "pluggy", "cantools", "yaml"})


@pytest.mark.skipif(shutil.which("lint-imports") is None, reason="import-linter (dev extra) not installed")
def test_the_layers_hold() -> None:
    """import-linter's contracts in pyproject.toml: each module imports only
    from layers below its own, and the run-time path no build-time library."""
    result = subprocess.run(["lint-imports", "--config", str(ROOT / "pyproject.toml")], cwd=ROOT,
                            capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 0, result.stdout[-3000:]
    assert "0 broken" in result.stdout


def _imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
    return out


def _plugin_sources() -> list[Path]:
    return sorted([*(ROOT / "plugins").rglob("*.py"), *(ROOT / "docs" / "tutorial").rglob("*.py")])


def test_plugins_import_only_the_public_face() -> None:
    """The bundled plugins and the tutorial's use only ``canplug`` and
    ``canplug.sim``, as a third party's plugin must."""
    sources = _plugin_sources()
    assert len(sources) >= 4  # cubemars, boards, odrive (and its simulator), the tutorial
    private = {str(path.relative_to(ROOT)): sorted(m for m in _imported_modules(path)
                                                   if m.startswith("canplug.") and m not in PUBLIC_FACE)
               for path in sources}
    assert {k: v for k, v in private.items() if v} == {}


def test_the_private_import_check_is_not_vacuous(tmp_path: Path) -> None:
    leaky = tmp_path / "leaky.py"
    leaky.write_text("from canplug import Device\nfrom canplug.bus import route_key\n", encoding="utf-8")
    assert _imported_modules(leaky) - PUBLIC_FACE == {"canplug.bus"}


def test_plugins_load_without_importing_a_simulator() -> None:
    """``canplug plugins`` (and ``check``, and a run on hardware) never import
    the ODrive's simulator: its model is named ``module:attribute``, imported
    when a simulation first builds one."""
    loaded = subprocess.run(
        [sys.executable, "-c", "import sys\nfrom canplug import load_plugins\n"
         "registry = load_plugins(strict=True)\nassert 'odrive' in registry.sim_models\n"
         "print('canplug_odrive.sim' in sys.modules, 'canplug.sim' in sys.modules)"],
        capture_output=True, text=True, check=True, timeout=60).stdout.split()
    assert loaded == ["False", "False"]


def test_a_lazy_simulator_model_that_cannot_be_imported_is_a_plugin_error() -> None:
    from canplug import PluginError
    from canplug.plugins import LazyFactory

    with pytest.raises(PluginError, match=r"plugin 'broken': simulator model 'no_such_module:Sim' "
                                          r"cannot be imported: ModuleNotFoundError"):
        LazyFactory("no_such_module:Sim", "broken").resolve()
    with pytest.raises(PluginError, match=r"'canplug.errors:__doc__' is a str, expected a factory"):
        LazyFactory("canplug.errors:__doc__", "odd").resolve()
