"""Plugin discovery: entry points of group ``canplug``, loaded once.

Each entry point is imported and registered with pluggy on its own, and its
hooks (``canplug_device_types``, ``canplug_sim_models``) are called and
validated on its own, so one broken plugin is reported (distribution, entry
point, error) without stopping the others. With ``strict=True`` any failure
raises :class:`PluginError`.

Loading is isolated: a plugin that raises anything at all (``SystemExit``
from ``sys.exit()`` at import, ``KeyboardInterrupt``, ...) is a broken plugin,
not the end of the command; what a plugin prints while it loads is kept off
standard output (which may carry JSON) and reported as warnings. A real
Ctrl-C while plugins load still interrupts.

**A YAML-only plugin** is an entry point naming a package that has no Python
module of its own (a directory without ``__init__.py``, which Python imports
as a namespace package, running nothing): its device types are the
``*.yaml`` files at the top of that directory (each one device type or a
list of them), beside their DBCs, read with
:func:`~canplug.config.load_device_types_file` (every error located by
file, line and key path). Nothing of the plugin is imported: the package
is found (``importlib.util.find_spec``), not loaded. One file that does not
load costs that device type alone (a failure of its own, naming the file);
the package's other files still load.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import logging
import os
import re
import signal
import sys
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from importlib.metadata import EntryPoint, entry_points
from typing import Any, TypeVar

import importlib.util
from pathlib import Path

import pluggy

from canplug import hookspecs
from canplug.device_type import DeviceType
from canplug.errors import CanplugError, ConfigError, PluginError, exception_text

__all__ = ["ENTRY_POINT_GROUP", "PLUGINS_VARIABLE", "BUILTIN_SIM_MODELS", "LazyFactory", "PluginInfo",
           "PluginFailure", "Registry", "load_plugins", "data_package"]

ENTRY_POINT_GROUP = "canplug"

_log = logging.getLogger("canplug.plugins")

PLUGINS_VARIABLE = "CANPLUG_PLUGINS"
"""The environment variable that pins which installed plugins load: their
entry-point names, separated by commas or spaces (``cubemars,boards``; empty:
none). Unset, every installed plugin loads. A test suite, a robot's service
or a CI job sets it so that what else is installed cannot change what runs."""

BUILTIN_SIM_MODELS = frozenset({"actuator", "imu", "power_board"})
"""Simulator models canplug itself provides (:mod:`canplug.sim`)."""

_T = TypeVar("_T")



_LAZY = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")


@dataclass(frozen=True)
class LazyFactory:
    """A simulator model a plugin names as ``"module:attribute"``: imported
    when a simulation first builds one, not when plugins load (``canplug
    plugins``, ``check`` and ``run`` on real hardware never pay for a
    simulator). A model that cannot be imported is a :class:`PluginError`
    naming the plugin, then."""

    target: str
    plugin: str

    def resolve(self) -> Callable[..., Any]:
        """The factory itself."""
        module, _, attribute = self.target.partition(":")
        out = io.StringIO()
        try:
            with contextlib.redirect_stdout(out), _no_stdin():
                factory = getattr(importlib.import_module(module), attribute)
        except BaseException as exc:  # the plugin's code: its fault is named, never a traceback
            if isinstance(exc, KeyboardInterrupt) and type(exc) is not KeyboardInterrupt:
                raise  # raised by a signal handler: a real interrupt
            # SystemExit or KeyboardInterrupt of its own included: a broken plugin,
            # not the end of the command
            raise PluginError(f"plugin {self.plugin!r}: simulator model {self.target!r} cannot be "
                              f"imported: {type(exc).__name__}: "
                              f"{_one_line(exc) or '(no message)'}") from None
        finally:
            for line in out.getvalue().splitlines():  # never onto stdout, which may carry JSON
                if line.strip():
                    _log.warning("plugin %r printed: %s", self.plugin, line.strip())
        if not callable(factory):
            raise PluginError(f"plugin {self.plugin!r}: simulator model {self.target!r} is a "
                              f"{type(factory).__name__}, expected a factory")
        return factory  # type: ignore[no-any-return]

    def __call__(self, device: Any, sim: Any) -> Any:
        """``factory(device, sim)``: see :func:`canplug.hookspecs.canplug_sim_models`."""
        return self.resolve()(device, sim)

@dataclass(frozen=True)
class PluginInfo:
    """A plugin that loaded, with the device types and simulator models it
    provides; ``files``: a YAML-only plugin's device-type files (empty for a
    Python plugin)."""

    plugin: str
    distribution: str
    device_types: tuple[str, ...]
    sim_models: tuple[str, ...] = ()
    files: tuple[str, ...] = ()


@dataclass(frozen=True)
class PluginFailure:
    """A plugin that did not load, and why."""

    plugin: str
    distribution: str
    error: str

    def __str__(self) -> str:
        return f"plugin {self.plugin!r} ({self.distribution}): {self.error}"


@dataclass
class Registry:
    """The device types and simulator models of all loaded plugins, by name;
    ``warnings``: what plugins printed while loading."""

    device_types: dict[str, DeviceType] = field(default_factory=dict)
    sim_models: dict[str, Callable[..., Any]] = field(default_factory=dict)
    plugins: list[PluginInfo] = field(default_factory=list)
    failures: list[PluginFailure] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def check_pending(self) -> None:
        """Run every device type's check still pending (a YAML-only plugin's
        types are checked against their DBCs when first used, so that loading
        plugins compiles nothing): a type that fails is dropped, its plugin's
        failure recorded with the located line, the plugin's other types kept.
        What ``canplug plugins`` and ``load_plugins(strict=True)`` do."""
        for info in list(self.plugins):
            kept = []
            for name in info.device_types:
                try:
                    self.device_types[name].run_pending_check()
                except ConfigError as exc:
                    del self.device_types[name]
                    self.failures.append(PluginFailure(info.plugin, info.distribution,
                                                       f"device type {name!r}: {exc}"))
                else:
                    kept.append(name)
            if len(kept) != len(info.device_types):
                self.plugins[self.plugins.index(info)] = replace(info, device_types=tuple(kept))


class _Interrupted(KeyboardInterrupt):
    """A real Ctrl-C (SIGINT) while plugins load: passed on, never a plugin's fault."""


@contextlib.contextmanager
def _real_interrupts() -> Iterator[None]:
    """Tell a real SIGINT apart from a plugin raising KeyboardInterrupt itself."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGINT)
    if previous is not signal.default_int_handler:
        yield  # someone (the CLI) handles SIGINT already: leave it be
        return

    def interrupted(signum: int, frame: object) -> None:
        raise _Interrupted

    signal.signal(signal.SIGINT, interrupted)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _distribution(ep: EntryPoint) -> str:
    dist = getattr(ep, "dist", None)
    if dist is None:
        return "unknown"
    return f"{dist.metadata['Name']} {dist.version}"


@contextlib.contextmanager
def _no_stdin() -> Iterator[None]:
    """An empty standard input while a plugin's code runs: one that asks for
    input (``input()``, a vendor SDK's licence prompt) fails at once, with an
    EOFError, instead of waiting for ever for a line nobody types."""
    saved = sys.stdin
    sys.stdin = io.StringIO()
    try:
        yield
    finally:
        sys.stdin = saved


def _isolated(name: str, registry: Registry, call: Callable[[], _T]) -> tuple[_T | None, str | None]:
    """Run a plugin's code: its result, or what it raised as text; what it
    printed becomes warnings."""
    out = io.StringIO()
    result: _T | None = None
    error: str | None = None
    try:
        with contextlib.redirect_stdout(out), _no_stdin():
            result = call()
    except KeyboardInterrupt as exc:
        if type(exc) is not KeyboardInterrupt:
            raise  # raised by a signal handler (ours, or the CLI's): a real interrupt
        error = f"KeyboardInterrupt: {_one_line(exc) or '(no message)'}"  # the plugin's own raise
    except BaseException as exc:  # noqa: BLE001 - a plugin must not end the command
        error = f"{type(exc).__name__}: {_one_line(exc) or '(no message)'}"
    for line in out.getvalue().splitlines():
        if line.strip():
            registry.warnings.append(f"plugin {name!r} printed: {line.strip()}")
    return result, error


def load_plugins(
    *,
    strict: bool = False,
    discovered: Iterable[EntryPoint] | None = None,
    extra: Sequence[tuple[str, object]] = (),
) -> Registry:
    """Load plugins from the ``canplug`` entry-point group (or ``discovered``),
    plus ``extra`` ``(name, plugin_object)`` pairs registered directly."""
    manager = pluggy.PluginManager(hookspecs.PROJECT_NAME)
    manager.add_hookspecs(hookspecs)
    registry = Registry()
    with _real_interrupts():
        # (name, distribution, the plugin object or a YAML-only package's folders, error)
        candidates: list[tuple[str, str, object | None, str | None]] = []
        eps: Iterable[EntryPoint]
        if discovered is not None:
            eps = discovered
        else:
            eps, missing = _pinned(entry_points(group=ENTRY_POINT_GROUP))
            candidates.extend((name, "not installed", None, f"named by {PLUGINS_VARIABLE} but no "
                               f"installed plugin has this entry-point name") for name in missing)
        for ep in sorted(eps, key=lambda e: e.name):
            reference = ep.value
            folders, error = _isolated(ep.name, registry, lambda: data_package(reference))
            if error is None and folders:
                candidates.append((ep.name, _distribution(ep), _YamlPackage(folders), None))
                continue
            obj, error = _isolated(ep.name, registry, ep.load)
            if error is not None:
                error = f"import of {ep.value!r} failed: {error}"
            candidates.append((ep.name, _distribution(ep), obj, error))
        candidates.extend((name, "registered directly", obj, None) for name, obj in extra)
        for name, dist, obj, error in candidates:
            if isinstance(obj, _YamlPackage):
                _load_yaml_plugin(registry, name, dist, obj.folders)
                continue
            if error is None:
                error = _register(manager, registry, name, dist, obj)
            if error is not None:
                registry.failures.append(PluginFailure(name, dist, error))
    if strict:
        registry.check_pending()  # every type now: strict means none may fail later
        if registry.failures:
            raise PluginError("; ".join(str(f) for f in registry.failures))
    return registry


def _pinned(eps: Iterable[EntryPoint]) -> tuple[list[EntryPoint], list[str]]:
    """``eps`` kept to those :data:`PLUGINS_VARIABLE` names (all when it is
    unset), and the names it gives that no entry point has."""
    found = list(eps)
    value = os.environ.get(PLUGINS_VARIABLE)
    if value is None:
        return found, []
    wanted = [name for name in re.split(r"[\s,]+", value) if name]
    return ([ep for ep in found if ep.name in wanted],
            sorted(set(wanted) - {ep.name for ep in found}))


@dataclass(frozen=True)
class _YamlPackage:
    """An entry point's package with no Python module: where its files are."""

    folders: list[Path]


def data_package(reference: str) -> list[Path] | None:
    """The directories of the package an entry point's ``reference`` names,
    if it is a package with no Python module of its own (no ``__init__.py``:
    a namespace package, whose import runs nothing), else ``None`` (a module,
    a package with code, an ``module:attribute`` reference). Nothing is
    imported but the parents of a dotted name."""
    if ":" in reference or not reference.strip():
        return None
    try:
        spec = importlib.util.find_spec(reference.strip())
    except (ImportError, ValueError):
        return None
    if spec is None or spec.origin not in (None, "namespace") or spec.submodule_search_locations is None:
        return None
    # an editable install's namespace path also holds its finder's hook: only directories count
    return [Path(p) for p in spec.submodule_search_locations if Path(p).is_dir()]


def _load_yaml_plugin(registry: Registry, name: str, dist: str, folders: Sequence[Path]) -> None:
    """Register a YAML-only plugin: every ``*.yaml`` device type of its
    package's directories; one that fails is a failure of its own."""
    # loaded here, not with the module: the simulator imports this module, and must not load
    # the host's engine (config builds systems)
    from canplug.config import load_device_types_file

    files = sorted({p.resolve() for folder in folders for p in folder.glob("*.yaml") if p.is_file()})
    if not files:
        registry.failures.append(PluginFailure(name, dist, (
            f"package directory {', '.join(map(str, folders))} has neither __init__.py nor a "
            "device-type *.yaml file; expected one or the other")))
        return
    found: list[DeviceType] = []
    for path in files:
        try:
            loaded = load_device_types_file(path, check_now=False)  # checked when used
        except CanplugError as exc:  # one located line: file, line, key path
            registry.failures.append(PluginFailure(name, dist, f"device-type file {exc}"))
            continue
        for device_type in loaded:
            owner = next((p.plugin for p in registry.plugins if device_type.name in p.device_types),
                         None)
            if owner is not None or any(t.name == device_type.name for t in found):
                registry.failures.append(PluginFailure(name, dist, (
                    f"device type {device_type.name!r} of {path} is already provided by plugin "
                    f"{owner or name!r}")))
                continue
            found.append(device_type)
    for device_type in found:
        registry.device_types[device_type.name] = device_type
    registry.plugins.append(PluginInfo(name, dist, tuple(t.name for t in found),
                                       files=tuple(str(p) for p in files)))


def _one_line(exc: BaseException) -> str:
    """An exception's text on one line (pydantic's span several), whatever
    its ``__str__`` does."""
    return "; ".join(line.strip() for line in exception_text(exc).splitlines() if line.strip())


def _hook_results(manager: pluggy.PluginManager, registry: Registry, hook: str,
                  name: str) -> tuple[list[Any], str | None]:
    results: list[Any] = []
    for impl in getattr(manager.hook, hook).get_hookimpls():
        if impl.plugin_name != name:
            continue
        result, error = _isolated(name, registry, impl.function)
        if error is not None:
            return [], f"{hook} raised {error}"
        results.append(result)
    return results, None


def _register(manager: pluggy.PluginManager, registry: Registry, name: str, dist: str,
              obj: object) -> str | None:
    try:
        manager.register(obj, name=name)
    except (ValueError, pluggy.PluginValidationError) as exc:
        return f"not a valid plugin: {exc}"
    error = _collect(manager, registry, name, dist)
    if error is not None:
        manager.unregister(name=name)
    return error


def _collect(manager: pluggy.PluginManager, registry: Registry, name: str, dist: str) -> str | None:
    hooks = ("canplug_device_types", "canplug_sim_models")
    if not any(i.plugin_name == name for hook in hooks
               for i in getattr(manager.hook, hook).get_hookimpls()):
        return ("implements no canplug hook (expected canplug_device_types or canplug_sim_models; "
                "a YAML-only plugin is a package without __init__.py, its *.yaml files its device "
                "types)")
    type_results, error = _hook_results(manager, registry, "canplug_device_types", name)
    if error is not None:
        return error
    found: list[DeviceType] = []
    for result in type_results:
        if not isinstance(result, list | tuple):
            return f"canplug_device_types: expected a list of DeviceType, got {type(result).__name__}"
        for item in result:
            if not isinstance(item, DeviceType):
                return (f"canplug_device_types: expected DeviceType items, got "
                        f"{type(item).__name__} ({item!r:.60})")
        found.extend(result)
    model_results, error = _hook_results(manager, registry, "canplug_sim_models", name)
    if error is not None:
        return error
    models: dict[str, Callable[..., Any]] = {}
    for result in model_results:
        if not isinstance(result, dict):
            return f"canplug_sim_models: expected a dict of name -> factory, got {type(result).__name__}"
        for model, factory in result.items():
            if isinstance(factory, str) and _LAZY.match(factory):
                factory = LazyFactory(factory, name)
            if not isinstance(model, str) or not callable(factory):
                return (f"canplug_sim_models: expected str -> callable (or 'module:name') items, "
                        f"got {model!r}: {type(factory).__name__}")
            if model in BUILTIN_SIM_MODELS:
                return f"canplug_sim_models: {model!r} is one of canplug's own simulator models"
            if model in registry.sim_models or model in models:
                return f"canplug_sim_models: simulator model {model!r} is already provided"
            models[model] = factory
    for device_type in found:
        if device_type.name in registry.device_types:
            owner = next(p.plugin for p in registry.plugins if device_type.name in p.device_types)
            return f"device type {device_type.name!r} is already provided by plugin {owner!r}"
    for device_type in found:
        registry.device_types[device_type.name] = device_type
    registry.sim_models.update(models)
    registry.plugins.append(PluginInfo(name, dist, tuple(t.name for t in found), tuple(models)))
    return None
