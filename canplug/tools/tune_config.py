"""Writing a tune's recommendation into the configuration file it came from
(``canplug tune --write``): the YAML text edited in place, comments, order
and every other key kept, the keys the recommendation sets replaced or
added."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml


if TYPE_CHECKING:
    from canplug.config_model import SystemSpec
    from canplug.tools.tune import TuneResult

__all__ = ["Key", "config_updates", "update_config_text", "write_recommendation"]


Key = tuple[str | int, ...]


def config_updates(result: TuneResult, spec: SystemSpec) -> dict[Key, float]:
    """The key paths and values that apply ``result``'s recommendation to the
    configuration ``spec`` was loaded from (``ValueError`` if it has none)."""
    rec = result.recommendation
    if rec is None:
        raise ValueError(f"no recommendation to apply ({result.reason})")
    updates: dict[Key, float] = {("tx", "inter_frame_delay_us"): rec.delay_us}
    if rec.frame_timeout_ms is not None:
        updates[("tx", "frame_timeout_ms")] = rec.frame_timeout_ms
    if rec.devices:
        names = {d.name: i for i, d in enumerate(spec.devices)}
        for name in rec.devices:
            updates[("devices", names[name], "command_rate_hz")] = rec.rate_hz
    else:
        updates[("loop", "rate_hz")] = rec.rate_hz
    return updates


def _scalar(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else repr(round(float(value), 6))


def update_config_text(text: str, updates: Mapping[Key, float]) -> str:
    """``text`` with the values at ``updates``' key paths replaced (or added),
    everything else byte for byte as it was: comments, layout, quoting. A
    value is spliced in where its scalar stands; a missing key is added to
    its mapping (block or flow style), a missing section at the end of the
    file. The result is checked: it must load as the original with exactly
    these changes, else :class:`ValueError`."""
    expected = yaml.safe_load(text)
    try:
        for path, value in updates.items():
            text = _update_one(text, path, value)
            _set(expected, path, value)
        loaded = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ValueError(f"the edited text does not load as the original with the new values "
                         f"({str(exc).splitlines()[0]})") from None
    if loaded != expected:
        raise ValueError("the edited text does not load as the original with the new values")
    return text


def _set(data: Any, path: Key, value: float) -> None:
    for part in path[:-1]:
        if isinstance(part, str) and not isinstance(data.get(part), dict) and not isinstance(
                data.get(part), list):
            data[part] = {}
        data = data[part]
    data[path[-1]] = value


def _update_one(text: str, path: Key, value: float) -> str:
    root = yaml.compose(text, Loader=yaml.SafeLoader)
    if not isinstance(root, yaml.MappingNode):
        raise ValueError("expected a mapping at the top of the file")
    node: yaml.Node = root
    for depth, part in enumerate(path):
        rest = path[depth + 1:]
        if isinstance(node, yaml.SequenceNode) and isinstance(part, int):
            node = node.value[part]
            continue
        if not isinstance(node, yaml.MappingNode) or not isinstance(part, str):
            raise ValueError(f"{_path_text(path[:depth])}: expected a mapping")
        child = next((v for k, v in node.value
                      if isinstance(k, yaml.ScalarNode) and k.value == part), None)
        if child is None:
            return _insert(text, node, node is root, part, _nested(rest, value))
        if rest and isinstance(child, yaml.ScalarNode) and child.tag.endswith(":null"):
            return _splice(text, child, " " + _nested(rest, value) if child.start_mark.index
                           == child.end_mark.index else _nested(rest, value))
        node = child
    if not isinstance(node, yaml.ScalarNode) or node.start_mark.line != node.end_mark.line:
        raise ValueError(f"{_path_text(path)}: expected a number on one line")
    span = text[node.start_mark.index:node.end_mark.index]
    if span.startswith(("&", "*", "!")):
        # an anchor is shared with its aliases, a tag would have to be kept: by hand
        raise ValueError(f"{_path_text(path)}: its value is written with a YAML anchor, alias "
                         f"or tag ({span!r}): expected a plain number to replace; edit it by hand")
    return _splice(text, node, _scalar(value))


def _path_text(path: Key) -> str:
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else part)
    return out or "the top"


def _nested(rest: Key, value: float) -> str:
    """``value`` under the keys ``rest`` as flow mappings: ``{a: {b: 1}}``."""
    out = _scalar(value)
    for part in reversed(rest):
        out = f"{{{part}: {out}}}"
    return out


def _splice(text: str, node: yaml.Node, new: str) -> str:
    return text[:node.start_mark.index] + new + text[node.end_mark.index:]


def _insert(text: str, mapping: yaml.MappingNode, is_root: bool, key: str, value: str) -> str:
    if mapping.flow_style:
        end = mapping.end_mark.index - 1
        if text[end] != "}":
            raise ValueError(f"cannot add {key!r}: the flow mapping does not end where expected")
        entry = f"{key}: {value}"
        return text[:end] + (f", {entry}" if mapping.value else entry) + text[end:]
    if is_root:
        return text + ("" if text.endswith("\n") or not text else "\n") + f"{key}: {value}\n"
    first = mapping.value[0][0]
    indent = " " * first.start_mark.column
    at = first.start_mark.index
    return text[:at] + f"{key}: {value}\n{indent}" + text[at:]


def write_recommendation(path: str | Path, result: TuneResult, spec: SystemSpec) -> dict[Key, float]:
    """Write ``result``'s recommendation into the configuration file at ``path``
    (see :func:`update_config_text`): a new file beside it replaces it in one
    step, with the original's permissions. Returns the updates made."""
    from canplug.config import read_config_text

    target = Path(path)
    updates = config_updates(result, spec)
    new = update_config_text(read_config_text(target), updates)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as out:
            out.write(new)
        shutil.copymode(target, tmp)
        os.replace(tmp, target)
    except BaseException:
        with _ignored():
            os.unlink(tmp)
        raise
    return updates


@contextmanager
def _ignored() -> Iterator[None]:
    try:
        yield
    except OSError:
        pass
