"""Load a YAML configuration (safe YAML) into a :class:`SystemSpec`.

Every error becomes one :class:`ConfigError` that names the file, the line,
the key path (``devices[2].node_id``), what was expected and what was found.

A file is read once (only a regular file, of bounded size: :mod:`canplug.config_files`)
and composed once into a YAML node tree, bounded in nesting depth and in what
aliases may add (an alias bomb or a recursive alias is refused, not expanded);
duplicate keys are found on that tree by their loaded values (``1`` and
``0x1`` are one key), the data is constructed from it, and every later error
(device types, wire ids, the bus budget) is located on the same tree.
"""

from __future__ import annotations

import contextlib
import gc
import re
import types
import typing
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
import yaml.composer
import yaml.constructor
import yaml.parser
import yaml.reader
import yaml.resolver
import yaml.scanner
from pydantic import BaseModel, ValidationError
from pydantic_core import ErrorDetails

from canplug.budget import BusBudget, analyse
from canplug.feasibility import check_system
from canplug.clock import Clock
from canplug.errors import ConfigError, DeviceTypeError
from canplug.device_type import DeviceType
from canplug.device_type_spec import DeviceTypeSpec
from canplug.config_model import BusSpec, LocatedValueError, SystemSpec
from canplug.config_files import UnreadableFile, read_regular_file
from canplug.system import BusFactory, CanSystem

__all__ = [
    "BusOverride",
    "LoadedSystem",
    "MAX_YAML_DEPTH",
    "MAX_ALIAS_NODES",
    "load_config",
    "load_config_text",
    "load_device_type_file",
    "load_system",
    "read_config_text",
    "validate_system",
    "check_budget",
    "format_key_path",
    "SystemCheck",
    "select_bus",
]

Loc = tuple[str | int, ...]

MAX_YAML_DEPTH = 64
"""Most levels of nested mappings and lists in a YAML file (aliases included):
a configuration needs about six; thousands would exhaust the stack."""

MAX_ALIAS_NODES = 100_000
"""Most YAML nodes that aliases of mappings and lists may add to a file, all together:
generous for sharing a few settings (``policy: *fast``), far below what an
alias bomb ("billion laughs") expands to."""


def format_key_path(loc: Loc) -> str:
    """``("devices", 2, "node_id")`` -> ``devices[2].node_id``."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


def load_config(path: str | Path) -> SystemSpec:
    """Read and validate the configuration file at ``path``."""
    return load_config_text(read_config_text(path), file=str(path))


def read_config_text(path: str | Path) -> str:
    """The text of the configuration file at ``path``; :class:`ConfigError`
    if it is missing, not a regular file (a directory, FIFO, device), larger
    than :data:`canplug.config_files.MAX_FILE_BYTES`, unreadable or not UTF-8."""
    return _decode(_read(path, "a configuration file"), str(path))


def _read(path: str | Path, what: str) -> bytes:
    try:
        return read_regular_file(path)
    except UnreadableFile as exc:
        reason = f"expected {what}, found nothing at this path" if exc.missing else exc.reason
        raise ConfigError(reason, file=str(path)) from None


def _decode(raw: bytes, file: str) -> str:
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ConfigError(f"expected UTF-8 text, found byte 0x{raw[exc.start]:02x}",
                          file=file, line=line) from None


def load_config_text(text: str, *, file: str = "<string>") -> SystemSpec:
    """Validate configuration ``text``; ``file`` is only used in messages."""
    return _load_config_tree(text, file)[0]


def _load_config_tree(text: str, file: str) -> tuple[SystemSpec, yaml.Node]:
    return _validate_yaml(SystemSpec, text, file, empty="expected a mapping with at least "
                          "'devices', found an empty file")


# ---- YAML: compose once, bounded ---------------------------------------------


class _LimitError(yaml.MarkedYAMLError):
    """A YAML document beyond what canplug reads (depth, aliases)."""


class _BoundedComposer(yaml.composer.Composer):
    """PyYAML's composer, bounded: collections nest at most
    :data:`MAX_YAML_DEPTH` deep (an alias counts as the node it names),
    aliases add at most :data:`MAX_ALIAS_NODES` nodes in all, and an alias
    inside the node it names (a cycle) is refused. Aliased nodes are measured
    once (their expanded size and height), so nothing here expands them."""

    def __init__(self) -> None:
        super().__init__()
        self._depth = 0  # collections open around the node being composed
        self._open: set[str] = set()  # anchors whose node is being composed
        self._added = 0  # nodes added by aliases so far
        self._extent: dict[int, tuple[int, int]] = {}  # id(node) -> (expanded size, height)

    if typing.TYPE_CHECKING:  # provided by the parser this is mixed with
        def peek_event(self) -> Any: ...

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node:
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            anchor = str(event.anchor)
            mark: Any = event.start_mark
            if anchor in self._open:
                raise _LimitError(problem=f"recursive alias *{anchor}: it is inside the node "
                                  f"&{anchor} names; expected an alias to a node defined before it",
                                  problem_mark=mark)
            node = typing.cast(yaml.Node, super().compose_node(parent, index))  # undefined: raises
            size, height = self._measure(node)
            if self._depth + height > MAX_YAML_DEPTH:
                raise _LimitError(problem=f"alias *{anchor} nests the document deeper than "
                                  f"{MAX_YAML_DEPTH} levels; expected at most {MAX_YAML_DEPTH}",
                                  problem_mark=mark)
            self._added += size if height else 0  # a scalar's alias cannot multiply anything
            if self._added > MAX_ALIAS_NODES:
                raise _LimitError(problem=f"alias *{anchor}: expected aliases to add at most "
                                  f"{MAX_ALIAS_NODES} nodes in all, found more (an alias bomb?)",
                                  problem_mark=mark)
            return node
        collection = isinstance(event, (yaml.SequenceStartEvent, yaml.MappingStartEvent))
        if collection:
            if self._depth >= MAX_YAML_DEPTH:
                raise _LimitError(problem=f"expected mappings and lists nested at most "
                                  f"{MAX_YAML_DEPTH} deep, found deeper nesting",
                                  problem_mark=event.start_mark)
            self._depth += 1
        anchor = event.anchor
        if anchor is not None:
            self._open.add(anchor)
        try:
            return typing.cast(yaml.Node, super().compose_node(parent, index))
        finally:
            if collection:
                self._depth -= 1
            if anchor is not None:
                self._open.discard(anchor)

    def _measure(self, node: yaml.Node) -> tuple[int, int]:
        """Size (nodes, aliases expanded) and height (collection levels) of
        ``node``. Its own children were composed within the depth bound, and
        the aliases among them were measured when composed, so the recursion
        stays within :data:`MAX_YAML_DEPTH`."""
        known = self._extent.get(id(node))
        if known is not None:
            return known
        if isinstance(node, yaml.SequenceNode):
            children: list[yaml.Node] = list(node.value)
        elif isinstance(node, yaml.MappingNode):
            children = [part for pair in node.value for part in pair]
        else:
            self._extent[id(node)] = (1, 0)  # a scalar
            return 1, 0
        size, height = 1, 1
        for child in children:
            child_size, child_height = self._measure(child)
            size += child_size
            height = max(height, child_height + 1)
        self._extent[id(node)] = (size, height)
        return size, height


_SCALAR_KINDS = {"bool": "a bool (true/false, yes/no, on/off)"}


def _guarded(construct: Callable[[Any, yaml.Node], Any]) -> Callable[[Any, yaml.Node], Any]:
    """``construct`` with its bare Python errors turned into a located
    ConstructorError: PyYAML lets a plain ``2020-13-45`` (a timestamp),
    ``!!int abc``, ``!!bool maybe`` or an integer of 5,000 digits raise
    ValueError, KeyError or AttributeError."""

    def guarded(constructor: Any, node: yaml.Node) -> Any:
        try:
            return construct(constructor, node)
        except yaml.YAMLError:
            raise
        except Exception as exc:  # noqa: BLE001 - any of them is a bad scalar
            kind = str(node.tag).rsplit(":", 1)[-1]
            reason = "" if isinstance(exc, LookupError) else str(exc).split("; use sys.", 1)[0]
            expected = _SCALAR_KINDS.get(kind, f"a valid {kind}")
            raise yaml.constructor.ConstructorError(
                None, None, f"expected {expected}, found {_shorten(repr(node.value))}"
                + (f" ({reason})" if reason else ""), node.start_mark) from None
    return guarded


class _GuardedConstructor(yaml.constructor.SafeConstructor):
    """SafeConstructor whose scalar errors are located (see :func:`_guarded`)."""


for _kind in ("int", "float", "bool", "timestamp"):
    _tag = f"tag:yaml.org,2002:{_kind}"
    _GuardedConstructor.add_constructor(
        _tag, _guarded(yaml.constructor.SafeConstructor.yaml_constructors[_tag]))


class _PyLoader(yaml.reader.Reader, yaml.scanner.Scanner, yaml.parser.Parser,
                _BoundedComposer, _GuardedConstructor, yaml.resolver.Resolver):
    """Safe loading in pure Python, every bound checked as it composes, each
    error at its own line: the reference, and the fallback of the fast path."""

    def __init__(self, text: str) -> None:
        yaml.reader.Reader.__init__(self, text)
        yaml.scanner.Scanner.__init__(self)
        yaml.parser.Parser.__init__(self)
        _BoundedComposer.__init__(self)
        _GuardedConstructor.__init__(self)
        yaml.resolver.Resolver.__init__(self)


def _fast_loader() -> Any:
    """libyaml's parser and composer with the safe constructor: four times
    faster than pure Python, and safe to compose with because libyaml refuses
    to nest deeper than 1000 (so its recursion cannot exhaust the C stack),
    checked here; None without libyaml or without that limit."""
    if not getattr(yaml, "__with_libyaml__", False):
        return None
    from yaml._yaml import CParser

    class _CLoader(CParser, _GuardedConstructor, yaml.resolver.Resolver):
        def __init__(self, text: str) -> None:
            CParser.__init__(self, text)
            _GuardedConstructor.__init__(self)
            yaml.resolver.Resolver.__init__(self)

    probe = _CLoader("[" * 1001 + "]" * 1001)
    try:
        probe.get_single_node()
    except yaml.YAMLError:
        return _CLoader
    finally:
        probe.dispose()
    return None


_FAST_LOADER = _fast_loader()

# Errors whose words differ between libyaml and PyYAML: on one of these the
# text is parsed again in pure Python, so the message (and the line) is the
# one PyYAML gives, whichever parser found it.
_PARSER_ERRORS = (yaml.reader.ReaderError, yaml.scanner.ScannerError, yaml.parser.ParserError)

_LINE_BREAK = re.compile("\r\n|[\n\r\x85\u2028\u2029]")


class _AliasLimit(Exception):
    """The fast path found aliases beyond the bounds: the pure-Python composer
    says where."""


def _parse_yaml(text: str, file: str) -> tuple[yaml.Node | None, Any]:
    """Compose ``text`` once, refuse duplicate keys, construct the data from
    the same nodes. Every failure is one located :class:`ConfigError`."""
    try:
        if _FAST_LOADER is not None:
            try:
                return _compose_and_construct(_FAST_LOADER, text, file)
            except (*_PARSER_ERRORS, _AliasLimit):
                pass
        return _compose_and_construct(_PyLoader, text, file)
    except _LimitError as exc:
        mark = exc.problem_mark
        raise ConfigError(f"YAML error: {exc.problem}", file=file,
                          line=mark.line + 1 if mark is not None else None) from None
    except yaml.reader.ReaderError as exc:
        line = len(_LINE_BREAK.findall(text, 0, exc.position)) + 1
        found = f"U+{exc.character:04X}" if isinstance(exc.character, int) else repr(exc.character)
        raise ConfigError(f"YAML error: expected printable characters, found {found} "
                          f"({exc.reason} in YAML)", file=file, line=line) from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        if exc.context_mark is not None and (mark is None or mark.index >= len(text.rstrip())):
            mark = exc.context_mark  # noticed at the end of the stream: point at what is unclosed
        problem = exc.problem or exc.context or "invalid YAML"
        if exc.context and exc.problem and not exc.context.startswith("while "):
            problem = f"{exc.context}, {exc.problem}"  # e.g. a second document in the stream
        raise ConfigError(f"YAML syntax error: {problem}", file=file,
                          line=mark.line + 1 if mark is not None else None) from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"YAML error: {exc}", file=file) from None


def _compose_and_construct(loader_class: Any, text: str, file: str) -> tuple[yaml.Node | None, Any]:
    loader = loader_class(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None, None
        if _check_tree(loader, node, file) and _aliases_beyond_bounds(node):
            raise _AliasLimit  # only the fast path gets here: the bounded composer raised first
        return node, loader.construct_document(node)
    finally:
        loader.dispose()


_M = typing.TypeVar("_M", bound=BaseModel)


def _validate_yaml(model: type[_M], text: str, file: str, *, empty: str,
                   context: Mapping[str, Any] | None = None) -> tuple[_M, yaml.Node]:
    """Parse ``text`` (safe YAML) into ``model``; one located ConfigError on
    failure. Returns the model and the composed tree, to locate later errors."""
    tree, data = _parse_yaml(text, file)
    if tree is None or data is None:
        raise ConfigError(empty, file=file)
    if not isinstance(data, dict):
        raise ConfigError(f"expected a mapping at the top level, found {type(data).__name__}",
                          file=file, line=1)
    return _validated(model, data, tree, file, context=context), tree


def _validated(model: type[_M], data: Any, tree: yaml.Node, file: str, *, prefix: Loc = (),
               context: Mapping[str, Any] | None = None) -> _M:
    """``data`` (the part of the composed ``tree`` at ``prefix``) as ``model``;
    one ConfigError located in ``tree`` on failure."""
    try:
        return model.model_validate(data, context=context)
    except ValidationError as exc:
        errors = exc.errors()
        first = next((e for e in errors if e["type"] == "extra_forbidden"), errors[0])
        message, loc = _describe(first, model)
        if len(errors) > 1:
            message += f" (and {len(errors) - 1} more error{'s' if len(errors) > 2 else ''})"
        path, line = _locate(tree, prefix + loc, missing=first["type"] == "missing")
        raise ConfigError(message, file=file, line=line, key_path=format_key_path(path)) from None


_VERBATIM_KEY_TAGS = {"tag:yaml.org,2002:merge", "tag:yaml.org,2002:value"}


def _check_tree(constructor: yaml.constructor.BaseConstructor, root: yaml.Node,
                file: str) -> bool:
    """Walk the composed tree once, in document order, each collection once
    however many aliases name it: refuse nesting beyond
    :data:`MAX_YAML_DEPTH` and duplicate keys. Return whether a collection is
    reached twice (an alias of a mapping or list, whose expansion
    :func:`_aliases_beyond_bounds` then judges).

    YAML lets a later key silently win; a config must not. Keys are compared
    as loaded, as the mapping will hold them: ``1``, ``0x1`` and ``1.0`` are
    one key, as are ``true`` and ``True``."""
    visited: set[int] = set()
    shared = False
    stack: list[tuple[yaml.Node, Loc]] = [(root, ())]
    while stack:
        node, loc = stack.pop()
        if id(node) in visited:
            shared = True
            continue
        visited.add(id(node))
        if len(loc) >= MAX_YAML_DEPTH:
            raise _LimitError(problem=f"expected mappings and lists nested at most "
                              f"{MAX_YAML_DEPTH} deep, found deeper nesting",
                              problem_mark=node.start_mark)
        children: list[tuple[yaml.Node, Loc]] = []
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, tuple[str, int]] = {}
            for key_node, value_node in node.value:
                if not isinstance(key_node, yaml.ScalarNode):
                    children.append((key_node, (*loc, "?")))  # the constructor refuses it
                    continue
                raw = str(key_node.value)
                line = key_node.start_mark.line + 1
                key: Any = raw if key_node.tag in _VERBATIM_KEY_TAGS else \
                    constructor.construct_object(key_node, deep=True)
                hashable = _hashable(key)
                first = seen.get(key) if hashable else None
                if first is not None:
                    first_raw, first_line = first
                    same = "" if first_raw == raw else f", the same key as {first_raw!r}"
                    raise ConfigError(f"duplicate key {raw!r}{same} (first on line {first_line})",
                                      file=file, line=line, key_path=format_key_path((*loc, raw)))
                if hashable:
                    seen[key] = (raw, line)
                if not isinstance(value_node, yaml.ScalarNode):
                    children.append((value_node, (*loc, raw)))
        elif isinstance(node, yaml.SequenceNode):
            children = [(item, (*loc, index)) for index, item in enumerate(node.value)
                        if not isinstance(item, yaml.ScalarNode)]
        stack.extend(reversed(children))
    return shared


def _aliases_beyond_bounds(root: yaml.Node) -> bool:
    """Whether the aliases of mappings and lists in ``root`` (composed by
    libyaml, unbounded) break a bound of :class:`_BoundedComposer`: a cycle,
    more than :data:`MAX_YAML_DEPTH` levels once expanded, more than
    :data:`MAX_ALIAS_NODES` nodes added. Each collection is measured once, in
    document order (an anchor comes before its aliases), without expanding."""
    extent: dict[int, tuple[int, int]] = {}  # id -> (size, height), aliases expanded
    open_: set[int] = set()
    added = 0
    stack: list[tuple[yaml.Node, int, bool]] = [(root, 1, False)]
    while stack:
        node, depth, done = stack.pop()
        children = _collections_in(node)
        if done:
            size = 1 + len(_scalars_in(node))
            height = 1
            for child in children:
                child_size, child_height = extent[id(child)]
                size += child_size
                height = max(height, child_height + 1)
            extent[id(node)] = (size, height)
            open_.discard(id(node))
            continue
        known = extent.get(id(node))
        if known is not None:  # reached again: an alias
            added += known[0]
            if added > MAX_ALIAS_NODES or depth - 1 + known[1] > MAX_YAML_DEPTH:
                return True
            continue
        if id(node) in open_:
            return True  # an alias inside the node it names
        open_.add(id(node))
        stack.append((node, depth, True))
        stack.extend((child, depth + 1, False) for child in reversed(children))
    return False


def _collections_in(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.MappingNode):
        return [part for pair in node.value for part in pair if not isinstance(part, yaml.ScalarNode)]
    if isinstance(node, yaml.SequenceNode):
        return [item for item in node.value if not isinstance(item, yaml.ScalarNode)]
    return []


def _scalars_in(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.MappingNode):
        return [part for pair in node.value for part in pair if isinstance(part, yaml.ScalarNode)]
    if isinstance(node, yaml.SequenceNode):
        return [item for item in node.value if isinstance(item, yaml.ScalarNode)]
    return []


def _hashable(value: Any) -> bool:
    try:
        hash(value)
    except TypeError:
        return False
    return True


# ---- device-type files, the system, the budget -------------------------------


def load_device_type_file(path: str | Path) -> DeviceType:
    """A device type written as YAML (the fields of
    :class:`~canplug.device_type.DeviceTypeSpec`), with no Python: its ``dbc`` is
    relative to the YAML file. Errors name the file, line and key path. A
    file of several device types is :func:`load_device_types_file`'s."""
    types = load_device_types_file(path)
    if len(types) != 1:
        raise ConfigError(f"expected one device type, found {len(types)} (a list): load it with "
                          f"load_device_types_file", file=str(path), line=1)
    return types[0]


def load_device_types_file(path: str | Path, *, check_now: bool = True) -> list[DeviceType]:
    """The device types of a YAML file: one (a mapping, as
    :func:`load_device_type_file` reads it) or several (a list of them, which
    may share parts through YAML anchors and merge keys: models that differ
    only in their signal ranges). Errors name the file, line and key path
    (``[1].signal_ranges...`` for the second). ``check_now=False`` validates
    the schema now and leaves each type's check against its DBC for its first
    use (:attr:`~canplug.device_type.DeviceType.pending_check`, as located):
    what loading a plugin's types needs, when most of them go unused."""
    file = Path(path)
    return _device_types_from_text(_decode(_read(file, "a device-type file"), str(file)), file,
                                   check_now=check_now)


def _device_types_from_text(text: str, file: Path, *, check_now: bool = True) -> list[DeviceType]:
    tree, data = _parse_yaml(text, str(file))
    if tree is None or data is None:
        raise ConfigError("expected a device type mapping, found an empty file", file=str(file))
    if isinstance(data, dict):
        return [_device_type_of(data, tree, file, (), check_now=check_now)]
    if not isinstance(data, list) or not data:
        found = "an empty list" if isinstance(data, list) else type(data).__name__
        raise ConfigError(f"expected a device type (a mapping) or a list of them, found {found}",
                          file=str(file), line=1)
    types: list[DeviceType] = []
    for index, item in enumerate(data):
        if not isinstance(item, dict):
            path, line = _locate(tree, (index,), missing=False)
            raise ConfigError(f"expected a device type (a mapping), found {type(item).__name__}",
                              file=str(file), line=line, key_path=format_key_path(path))
        device_type = _device_type_of(item, tree, file, (index,), check_now=check_now)
        if any(t.name == device_type.name for t in types):
            path, line = _locate(tree, (index, "name"), missing=False)
            raise ConfigError(f"device type {device_type.name!r} twice in one file; expected "
                              f"a name per device type", file=str(file), line=line,
                              key_path=format_key_path(path))
        types.append(device_type)
    return types


def _device_type_of(data: Any, tree: yaml.Node, file: Path, prefix: Loc, *,
                    check_now: bool = True) -> DeviceType:
    spec = _validated(DeviceTypeSpec, data, tree, str(file), prefix=prefix)
    dbc = spec.dbc if spec.dbc.is_absolute() else (file.parent / spec.dbc).resolve()
    device_type = DeviceType(spec.model_copy(update={"dbc": dbc}))

    def check() -> None:
        from canplug.device_build import check_device_type  # build time: a codec per message

        try:
            check_device_type(device_type)  # against its DBC: the mistake is in this file
        except DeviceTypeError as exc:
            loc = prefix + (_parse_key_path(exc.key_path) if exc.key_path else ())
            raise DeviceTypeError(exc.message + ("" if exc.file is None else f" (in {exc.file})"),
                                  file=str(file),
                                  line=_locator(tree)(loc) if loc else None,
                                  key_path=format_key_path(loc) if loc else None) from None

    if check_now:
        check()
    else:
        device_type.pending_check = check
    return device_type


_Locate = Callable[[Loc], int | None]


def _locator(tree: yaml.Node | None) -> _Locate:
    def line(loc: Loc) -> int | None:
        return _locate(tree, loc, missing=False)[1] if tree is not None else None
    return line


def _text_locator(text: str | None, file: str | None) -> _Locate:
    """Lines in ``text``, composed on the first question (only an error asks)."""
    trees: list[yaml.Node | None] = []

    def line(loc: Loc) -> int | None:
        if text is None:
            return None
        if not trees:
            try:
                trees.append(_parse_yaml(text, file or "<string>")[0])
            except ConfigError:
                trees.append(None)
        return _locator(trees[0])(loc)
    return line


def validate_system(spec: SystemSpec, device_types: Mapping[str, DeviceType], *,
                    file: str | None = None, text: str | None = None,
                    clock: Clock | None = None, bus_factory: BusFactory | None = None) -> CanSystem:
    """Build an (unconfigured) :class:`CanSystem`: the checks that need the
    device types. Errors are located in ``file`` when its ``text`` is given."""
    return _validate_system(spec, device_types, file, _text_locator(text, file), clock, bus_factory)


def _validate_system(spec: SystemSpec, device_types: Mapping[str, DeviceType], file: str | None,
                     locate: _Locate, clock: Clock | None,
                     bus_factory: BusFactory | None) -> CanSystem:
    try:
        return CanSystem(spec, device_types, clock=clock, bus_factory=bus_factory)
    except ConfigError as exc:
        if exc.file is not None or file is None:
            raise
        line = locate(_parse_key_path(exc.key_path)) if exc.key_path else None
        raise exc.located(file=file, line=line) from None


def check_budget(system: CanSystem, *, file: str | None = None, text: str | None = None,
                 rate_hz: float | None = None) -> list[BusBudget]:
    """Bus budgets of ``system``; raise :class:`ConfigError` (located at the
    bus's ``bitrate``: ``bus.bitrate`` or ``buses[i].bitrate``) when a bus
    cannot carry its traffic even without stuffing."""
    return _check_budget(system, file, _text_locator(text, file), rate_hz)


def _check_budget(system: CanSystem, file: str | None, locate: _Locate,
                  rate_hz: float | None) -> list[BusBudget]:
    budgets = analyse(system, rate_hz=rate_hz)
    names = [b.name for b in system.spec.buses]
    for budget in budgets:
        if budget.error is not None:
            loc: Loc = ("buses", names.index(budget.bus), "bitrate") if names else ("bus", "bitrate")
            raise ConfigError(budget.error, file=file, line=locate(loc),
                              key_path=format_key_path(loc))
    return budgets


@dataclass(frozen=True)
class LoadedSystem:
    """A validated configuration: its spec, the (unconfigured) system, the bus
    budgets, and the warnings of the whole-configuration checks (one located
    line each: what holds only in part, keys that have no effect); with a bus
    selected (``--bus``), the spec and system of that bus alone, and the
    joints of the configuration's other buses."""

    spec: SystemSpec
    system: CanSystem
    budgets: list[BusBudget]
    warnings: list[str] = field(default_factory=list)
    other_joints: tuple[str, ...] = ()
    """With a bus selected: the joints of the devices on the other buses of
    the configuration (another process runs them)."""


def select_bus(spec: SystemSpec, name: str, *, file: str | None = None) -> SystemSpec:
    """The part of ``spec`` on bus ``name`` (``--bus``): that bus, the devices
    on it and the demo controller's targets of their joints; every other
    section as it is (the ``ros2`` section's gains of other joints are for the
    processes that run them). :class:`ConfigError` for a bus the
    configuration does not have, or one no device is on."""
    names = [bus.name for bus in spec.bus_specs]
    if name not in names:
        raise ConfigError(f"--bus: expected a bus of this configuration ({', '.join(names)}), "
                          f"found {name!r}", file=file)
    devices = [device for device in spec.devices if spec.bus_of(device) == name]
    if not devices:
        raise ConfigError(f"--bus {name}: no device of this configuration is on bus {name!r}",
                          file=file)
    joints = {device.joint_name for device in devices}
    update: dict[str, Any] = {
        "devices": devices,
        "controller": {j: t for j, t in spec.controller.items() if j in joints}}
    if spec.buses:
        update["buses"] = [bus for bus in spec.buses if bus.name == name]
    return spec.model_copy(update=update)


SystemCheck = Callable[[CanSystem], object]
"""A further check of a built system (the simulator's, say), raising a
:class:`ConfigError` with a key path that :func:`load_system` locates."""


@dataclass(frozen=True)
class BusOverride:
    """The command line's replacement of a configuration's bus transport
    (``--interface``, ``--channel``, ``--bitrate``, as moteus_tool's
    ``--can-iface`` and ``--can-chan``): each given value replaces the one
    of bus ``bus`` (``None``: the configuration's only bus)."""

    interface: str | None = None
    channel: str | int | None = None
    bitrate: int | None = None
    bus: str | None = None

    @property
    def empty(self) -> bool:
        """Whether it replaces nothing."""
        return self.interface is None and self.channel is None and self.bitrate is None

    def apply(self, spec: SystemSpec) -> SystemSpec:
        """``spec`` with the bus's transport replaced, checked as the file's
        would be; :class:`ConfigError` naming the option otherwise."""
        if self.empty:
            return spec
        given = " ".join(f"--{k} {v}" for k, v in (("interface", self.interface),
                                                    ("channel", self.channel),
                                                    ("bitrate", self.bitrate)) if v is not None)
        buses = spec.bus_specs
        names = [b.name for b in buses]
        if self.bus is None and len(buses) != 1:
            raise ConfigError(f"{given}: the configuration has {len(buses)} buses ({', '.join(names)}); "
                              f"expected one, or the bus to replace named (--bus NAME)")
        name = self.bus if self.bus is not None else names[0]
        if name not in names:
            raise ConfigError(f"{given}: expected a bus of the configuration ({', '.join(names)}), "
                              f"found {name!r}")
        target = next(b for b in buses if b.name == name)
        changes: dict[str, Any] = {k: v for k, v in (("interface", self.interface),
                                                     ("channel", self.channel),
                                                     ("bitrate", self.bitrate)) if v is not None}
        if "interface" in changes and "channel" not in changes and target.interface != changes["interface"]:
            changes.setdefault("options", {})  # another transport's options do not carry over
        try:
            replaced = BusSpec.model_validate({**target.model_dump(exclude_unset=True), **changes})
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in first["loc"]) or "bus"
            raise ConfigError(f"{given}: {where}: "
                              f"{str(first['msg']).removeprefix('Value error, ')}") from None
        if spec.buses:
            update: dict[str, Any] = {"buses": [replaced if b.name == name else b for b in spec.buses]}
        else:
            update = {"bus": replaced}
        try:  # checked whole again: two buses on one channel, a simulator's transport, ...
            return SystemSpec.model_validate({**dict(spec), **update})
        except ValidationError as exc:
            first = exc.errors()[0]
            raise ConfigError(f"{given}: {str(first['msg']).removeprefix('Value error, ')}") from None


def load_system(path: str | Path, device_types: Mapping[str, DeviceType], *,
                rate_hz: float | None = None, clock: Clock | None = None,
                bus_factory: BusFactory | None = None,
                checks: Sequence[SystemCheck] = (), probe: bool = False,
                bus_override: BusOverride | None = None, bus: str | None = None) -> LoadedSystem:
    """Every check of ``canplug check``: read the file once and compose it
    once, validate it, build the system against ``device_types``, run the
    further ``checks`` on it, and judge the bus budget (at ``rate_hz`` if
    given). Errors are :class:`ConfigError` located in the file (on the one
    composed tree). ``bus_override`` replaces a bus's transport first.

    ``bus`` (``--bus NAME``): the whole file is checked as without it, then
    the system of that bus alone is built (:func:`select_bus`), with that
    bus's budget; :attr:`LoadedSystem.other_joints` names the rest.

    ``probe``: the configuration is a probe (a step of ``canplug tune``, run to
    see how it fails), not one to run: what the whole-configuration checks
    (:mod:`canplug.feasibility`) refuse is only a warning."""
    with _collector_paused():
        return _load_system(path, device_types, rate_hz, clock, bus_factory, checks, probe,
                            bus_override, bus)


@contextlib.contextmanager
def _collector_paused() -> Iterator[None]:
    """No cyclic garbage collection while a configuration is built: building
    10,000 devices makes millions of objects that all live on, and the
    collector walked them again and again (a third of ``canplug check``'s
    time). Nothing built here is garbage in a cycle worth collecting early."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def _load_system(path: str | Path, device_types: Mapping[str, DeviceType], rate_hz: float | None,
                 clock: Clock | None, bus_factory: BusFactory | None,
                 checks: Sequence[SystemCheck], probe: bool,
                 bus_override: BusOverride | None, bus: str | None) -> LoadedSystem:
    file = str(path)
    spec, tree = _load_config_tree(read_config_text(path), file)
    if bus_override is not None:
        spec = bus_override.apply(spec)
    locate = _locator(tree)
    types = dict(device_types)
    loaded_types: dict[int, list[str]] = {}
    for index, name in enumerate(spec.device_types):
        type_file = Path(name) if Path(name).is_absolute() else Path(path).parent / name
        where: dict[str, Any] = {"file": file, "line": locate(("device_types", index)),
                                 "key_path": f"device_types[{index}]"}
        try:
            raw = read_regular_file(type_file)
        except UnreadableFile as exc:
            reason = "expected a device-type file, found nothing at this path" if exc.missing \
                else exc.reason
            raise ConfigError(f"{type_file}: {reason}", **where) from None
        for device_type in _device_types_from_text(_decode(raw, str(type_file)), type_file):
            if device_type.name in types:
                raise ConfigError(
                    f"device type {device_type.name!r} of {type_file} is already provided "
                    "(by a plugin or an earlier file); expected a new name", **where)
            types[device_type.name] = device_type
            loaded_types.setdefault(index, []).append(device_type.name)
    system = _validate_system(spec, types, file, locate, clock, bus_factory)
    for check in checks:
        try:
            check(system)
        except ConfigError as exc:
            if exc.file is not None:
                raise
            line = locate(_parse_key_path(exc.key_path)) if exc.key_path else None
            raise exc.located(file=file, line=line) from None
    budgets = _check_budget(system, file, locate, rate_hz)
    warnings: list[str] = []
    for finding in check_system(system, rate_hz=rate_hz):
        loc = _parse_key_path(finding.key_path)
        error = ConfigError(finding.message, file=file, line=locate(loc), key_path=finding.key_path)
        if finding.refused and not probe:
            raise error
        warnings.append(str(error))
    used = {d.type for d in spec.devices}
    for index, name in enumerate(spec.device_types):
        unused = [t for t in loaded_types.get(index, ()) if t not in used]
        if unused and len(unused) == len(loaded_types.get(index, ())):
            warnings.append(str(ConfigError(
                f"device type {unused[0]!r} of this file is used by no device: the entry has no "
                f"effect", file=file, line=locate(("device_types", index)),
                key_path=f"device_types[{index}]")))
    if bus is None:
        return LoadedSystem(spec, system, budgets, warnings)
    # the whole file is checked (its errors located by its own indices); now that bus alone
    part = select_bus(spec, bus, file=file)
    mine = {d.joint_name for d in part.devices}
    return LoadedSystem(part, _validate_system(part, types, file, locate, clock, bus_factory),
                        [b for b in budgets if b.bus == bus], warnings,
                        other_joints=tuple(d.joint_name for d in spec.devices
                                           if d.joint_name not in mine))


def _parse_key_path(path: str) -> Loc:
    loc: list[str | int] = []
    for part in path.replace("[", ".[").split("."):
        if not part:
            continue
        loc.append(int(part[1:-1]) if part.startswith("[") else part)
    return tuple(loc)


_SHORT = 80


def _shorten(text: str) -> str:
    """A quoted value cut to a readable length (a found value can be a whole list)."""
    return text if len(text) <= _SHORT else f"{text[:_SHORT - 20]}...{text[-12:]} ({len(text)} characters)"


def _found(value: Any) -> str:
    """``repr`` of a found value, short; an integer too long to print in
    decimal (Python refuses beyond 4300 digits) by its size."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 256:
        return f"an integer of {value.bit_length()} bits"
    try:
        return _shorten(repr(value))
    except (ValueError, RecursionError):
        return f"a {type(value).__name__}"


def _describe(error: ErrorDetails, model: type[BaseModel] = SystemSpec) -> tuple[str, Loc]:
    kind = error["type"]
    loc: Loc = tuple(error["loc"])
    found = error.get("input")
    if kind == "too_short":
        ctx0 = error.get("ctx") or {}
        return f"expected at least {ctx0.get('min_length')} item(s), found {len(found or ())}", loc
    if kind == "missing":
        return f"missing required key {loc[-1]!r}", loc
    if kind == "extra_forbidden":
        allowed = _allowed_keys(loc[:-1], model)
        hint = f"; expected one of {allowed}" if allowed else ""
        return f"unknown key {loc[-1]!r}{hint}", loc
    ctx = error.get("ctx") or {}
    cause = ctx.get("error")
    if isinstance(cause, LocatedValueError):
        return str(cause), loc + cause.loc  # cause.loc is relative to the model that raised
    msg = error["msg"]
    if msg.startswith("Value error, "):
        return msg[len("Value error, "):], loc
    if msg.startswith("Input should be "):
        return f"expected {msg[len('Input should be '):]}, found {_found(found)}", loc
    return f"{msg}, found {_found(found)}", loc


def _allowed_keys(loc: Loc, root: type[BaseModel]) -> list[str]:
    """Field names of the model at ``loc`` inside ``root``."""
    current: Any = root
    for part in loc:
        current = _step(current, part)
        if current is None:
            return []
    model = _as_model(current)
    return sorted(model.model_fields) if model is not None else []


def _as_model(annotation: Any) -> type[BaseModel] | None:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        for arg in typing.get_args(annotation):
            model = _as_model(arg)
            if model is not None:
                return model
    return None


def _step(annotation: Any, part: str | int) -> Any:
    model = _as_model(annotation)
    if model is not None:
        field = model.model_fields.get(str(part))
        return None if field is None else field.annotation
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (list, tuple) and args:
        return args[0]
    if origin is dict and len(args) == 2:
        return args[1]
    return None


def _locate(tree: yaml.Node | None, loc: Loc, *, missing: bool) -> tuple[Loc, int | None]:
    """Follow ``loc`` through the composed YAML; return the part of it that
    exists in the file (plus a missing key's name) and the line it is on.
    A mapping key may itself contain dots (``MIT_Command.v_des``): when a part
    is not a key, the dotted join of it and the following parts is tried."""
    node = tree
    found: list[str | int] = []
    line = tree.start_mark.line + 1 if tree is not None else None
    index = 0
    while index < len(loc):
        part = loc[index]
        child: yaml.Node | None = None
        key_line: int | None = None
        used = 1
        if isinstance(node, yaml.MappingNode):
            keys = {str(k.value): (k, v) for k, v in node.value if isinstance(k, yaml.ScalarNode)}
            for width in range(1, len(loc) - index + 1):
                parts = loc[index:index + width]
                if not all(isinstance(p, str) for p in parts):
                    break
                candidate = ".".join(str(p) for p in parts)
                if candidate in keys:
                    key_node, child = keys[candidate]
                    key_line, used, part = key_node.start_mark.line + 1, width, candidate
                    break
        elif isinstance(node, yaml.SequenceNode) and isinstance(part, int) and part < len(node.value):
            child = node.value[part]
            key_line = child.start_mark.line + 1
        if child is None:
            if missing and index == len(loc) - 1:
                found.append(part)
            break
        found.append(part)
        node, line = child, key_line
        index += used
    return tuple(found), line
