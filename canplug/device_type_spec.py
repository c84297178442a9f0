"""The device-type schema: what a plugin says about a kind of device.

A device type names its DBC and declares, **per message**, the role it plays:

- **feedback streams** (``feedback``), each of a kind: ``reply`` (the device
  answers a command), ``broadcast`` (the device sends on its own timer, its
  period from the DBC's ``GenMsgCycleTime`` or declared), or ``query`` (the
  host asks, by a request message or a remote frame, outside the control
  path). Each stream has its own freshness.
- **commands** (``commands``): the messages the control loop sends, each
  with its command interfaces, its rate, and the reply stream it expects, or
  none (fire-and-forget setpoints owe nothing).
- **actions** (``actions``): named frames built from any DBC message of the
  type, with fixed signal values or a raw payload: enable, disable, zero,
  clear errors. The lifecycle and the safety policies refer to actions
  (``on_activate``, ``on_deactivate``, ``on_watchdog``, ``on_fault``,
  ``on_recover``), and they are callable (:meth:`CanSystem.act
  <canplug.system.CanSystem.act>`, ``canplug act``).

Addressing (how a node id turns a DBC id into a wire id) belongs to the
message, whatever role it plays: ``addressing`` for all of the type's
messages, ``message_addressing`` for the exceptions. Faults (``faults``) are
signals whose values name device-reported faults, as codes or bit masks,
their names from the DBC's value tables.

The Python class :class:`~canplug.device_type.DeviceType` carries such a
spec and the small conversion methods a plugin may override for what a DBC
cannot say.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, field_validator,
                      model_validator)

__all__ = [
    "StreamKind",
    "Scope",
    "LifecycleEvent",
    "FaultKind",
    "AddressingSpec",
    "IdFieldSpec",
    "ReceivedSpec",
    "ParameterSpec",
    "ParameterRef",
    "FeedbackSpec",
    "CommandSpec",
    "ActionSpec",
    "StateInterfaceSpec",
    "CommandInterfaceSpec",
    "FaultSpec",
    "SignalRange",
    "InterfaceScale",
    "SimStatusSpec",
    "TypeSimSpec",
    "OnStale",
    "FeedbackOutOfRange",
    "PolicySpec",
    "DeviceTypeSpec",
    "OLD_SCHEMA_KEYS",
    "LocatedValueError",
]

StreamKind = Literal["reply", "broadcast", "query", "event"]
"""How a feedback stream comes: a ``reply`` to a command, a ``broadcast`` on
the device's own timer, the answer to a host's ``query``, or an ``event``
the device sends when something happens (a fault report): no period, never
expected."""

Scope = Literal["joint", "device"]
"""Whether an interface is named ``<joint>/x`` or ``<device>/x``."""

LifecycleEvent = Literal["activate", "deactivate", "watchdog", "fault", "recover"]
"""When a device type's actions are sent (see :class:`DeviceTypeSpec`)."""

FaultKind = Literal["code", "bitmask"]
"""A fault signal holds one ``code`` (0: none), or a ``bitmask`` of flags."""


_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_INTERFACE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)*$")
"""An interface's local name: an identifier, or identifiers joined by dots
(``orientation.x``, as ros2_control's IMU sensor broadcaster names them)."""
_UNIT_MAX = 32
_HEX = re.compile(r"^([0-9A-Fa-f]{2}){0,64}$")

# Physical bounds: a timeout in hours, not 1e303 ms.
_HOUR_MS = 3_600_000.0
_RATE_MAX_HZ = 100_000.0
_RATE_MIN_HZ = 1e-3  # once in about 17 minutes
_SIGNAL_VALUE = 1e15  # fixed signal values: beyond any physical quantity a DBC scales to

Ms = Annotated[float, Field(gt=0, le=_HOUR_MS)]
"""A duration in milliseconds, at most an hour."""
Hz = Annotated[float, Field(ge=_RATE_MIN_HZ, le=_RATE_MAX_HZ)]
"""A rate in hertz."""
SignalValue = Annotated[float, Field(ge=-_SIGNAL_VALUE, le=_SIGNAL_VALUE)]
"""A fixed physical signal value."""


class LocatedValueError(ValueError):
    """A model-level validation error that knows its key path (relative to
    the model that raised it), so the configuration loader can point at it."""

    def __init__(self, message: str, loc: tuple[str | int, ...]) -> None:
        super().__init__(message)
        self.loc = loc


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def _identifier(value: str, what: str = "name") -> str:
    if not _NAME.match(value):
        raise ValueError(f"{what}: expected an identifier ([A-Za-z_][A-Za-z0-9_]*), got {value!r}")
    return value


class AddressingSpec(_Strict):
    """How a node id maps a DBC message id to the id on the wire.

    - ``fixed``: wire id = ``wire_id`` if given, else the DBC id; every device
      of the type shares it, so it only suits single-instance messages.
    - ``offset``: wire id = (``base`` if given, else the DBC id) + node id.
    - ``shift``: wire id = (node id << ``shift``) | DBC id (ODrive style; with
      shift 5, node 3 and DBC id 0x0C give 0x6C); the DBC id must fit below
      bit ``shift``.
    - ``field``: the node id in a bit field of the id, anywhere: wire id =
      DBC id | (node id << ``lsb``), the node id below ``2**width`` and the
      DBC id's bits ``lsb .. lsb + width - 1`` zero (CyberGear: the motor id
      in bits 7..0 of a command, 15..8 of a reply; J1939: the source address
      in bits 7..0). ``shift`` is the field above the DBC id.
    - ``payload``: wire id = ``wire_id`` if given, else the DBC id, shared by all
      devices; the node id is the value of the DBC signal named ``signal``.
    """

    scheme: Literal["fixed", "offset", "shift", "field", "payload"]
    shift: int | None = Field(default=None, ge=1, le=28)
    base: int | None = Field(default=None, ge=0, le=0x1FFFFFFF)
    wire_id: int | None = Field(default=None, ge=0, le=0x1FFFFFFF)
    signal: str | None = None
    lsb: int | None = Field(default=None, ge=0, le=28)
    width: int | None = Field(default=None, ge=1, le=29)

    @model_validator(mode="after")
    def _check_params(self) -> AddressingSpec:
        if self.scheme == "payload" and not self.signal:
            raise ValueError("scheme 'payload' needs 'signal': the DBC signal holding the node id")
        if self.scheme != "payload" and self.signal is not None:
            raise ValueError(f"'signal' is only for scheme 'payload', not {self.scheme!r}")
        if self.scheme == "offset" and self.wire_id is not None:
            raise ValueError("scheme 'offset' takes 'base', not 'wire_id'")
        if self.scheme != "offset" and self.base is not None:
            raise ValueError(f"'base' is only for scheme 'offset', not {self.scheme!r}")
        if (self.scheme == "shift") != (self.shift is not None):
            raise ValueError("scheme 'shift' needs 'shift' (bits), and only it takes one")
        if self.scheme == "shift" and self.wire_id is not None:
            raise ValueError("scheme 'shift' takes 'shift', not 'wire_id'")
        is_field = self.scheme == "field"
        if is_field != (self.lsb is not None) or is_field != (self.width is not None):
            raise ValueError("scheme 'field' needs 'lsb' and 'width' (the node id's bits), and "
                             "only it takes them")
        if is_field and self.wire_id is not None:
            raise ValueError("scheme 'field' takes 'lsb' and 'width', not 'wire_id'")
        if self.lsb is not None and self.width is not None and self.lsb + self.width > 29:
            raise LocatedValueError(f"expected lsb + width <= 29 (an id has 29 bits at most), "
                                    f"found {self.lsb} + {self.width}", ("width",))
        return self


class ParameterSpec(_Strict):
    """A device parameter: a number each device of the type has, set in its
    configuration (``devices[].parameters``) or for every device of a bus
    (``buses[].parameters``), else ``default``; used in ids (an id field's
    ``parameter``) and payloads (``{parameter: name}`` as a signal's value).
    The host's own CAN id on a bus of CyberGears, a J1939 source address."""

    default: SignalValue | None = None
    minimum: SignalValue | None = None
    maximum: SignalValue | None = None
    description: str = ""

    @model_validator(mode="after")
    def _ordered(self) -> ParameterSpec:
        low = -math.inf if self.minimum is None else self.minimum
        high = math.inf if self.maximum is None else self.maximum
        if low > high:
            raise LocatedValueError(f"expected minimum <= maximum, found {self.minimum} > "
                                    f"{self.maximum}", ("maximum",))
        if self.default is not None and not low <= self.default <= high:
            raise LocatedValueError(f"expected a default within {self.minimum}..{self.maximum}, "
                                    f"found {self.default}", ("default",))
        return self


class ParameterRef(_Strict):
    """A signal's value taken from a device parameter: ``{parameter: host_id}``."""

    parameter: str

    @field_validator("parameter")
    @classmethod
    def _name(cls, value: str) -> str:
        return _identifier(value, "parameter")


class IdFieldSpec(_Strict):
    """A field of a message's arbitration id: bits ``lsb .. lsb + width - 1``
    of the 29-bit (or 11-bit) id, a signal of the frame like a payload one:
    its physical value is ``raw * scale + offset`` (raw ``signed`` or not),
    within ``minimum .. maximum`` (default: what the bits hold), named by
    ``names`` (a value table, as a DBC's ``VAL_``: a code's name, or of a
    bit mask each bit's), in ``unit``.

    Where its value comes from:

    - ``value`` (a constant) or ``parameter`` (a device parameter): the same
      in every frame of the device; part of the message's address, so a
      received frame must carry it to be the device's (a reply to another
      host is another's);
    - neither: data. Sent, it takes its value like a payload signal: from a
      command interface naming it, a command's or action's ``signals``, a
      query's ``payload`` (else 0 raw); received, it is masked out of the
      address (a fault bit or a mode does not make the frame unknown) and
      decoded with the payload, usable in interfaces, faults and ``match``.
    """

    lsb: int = Field(ge=0, le=28)
    width: int = Field(ge=1, le=29)
    signed: bool = False
    scale: Scale = 1.0
    offset: Offset = 0.0
    minimum: SignalValue | None = None
    maximum: SignalValue | None = None
    unit: str = ""
    names: dict[int, str] = Field(default_factory=dict)
    value: SignalValue | None = None
    parameter: str | None = None

    @model_validator(mode="after")
    def _consistent(self) -> IdFieldSpec:
        if self.lsb + self.width > 29:
            raise LocatedValueError(f"expected lsb + width <= 29 (an id has 29 bits at most), "
                                    f"found {self.lsb} + {self.width}", ("width",))
        if self.value is not None and self.parameter is not None:
            raise LocatedValueError("an id field is a constant 'value' or a 'parameter', not both",
                                    ("parameter",))
        if self.parameter is not None:
            _identifier(self.parameter, "parameter")
        if (self.minimum is not None and self.maximum is not None
                and self.minimum > self.maximum):
            raise LocatedValueError(f"expected minimum <= maximum, found {self.minimum} > "
                                    f"{self.maximum}", ("maximum",))
        return self

    @property
    def fixed(self) -> bool:
        """Whether the field's value is the same in every frame of a device
        (a constant or a parameter): part of the address, not data."""
        return self.value is not None or self.parameter is not None

    @property
    def mask(self) -> int:
        """The field's bits in the id."""
        return ((1 << self.width) - 1) << self.lsb


class ReceivedSpec(_Strict):
    """How the frames of a DBC message that the device sends are laid out,
    when not as those the host sends on it (one message for a request and
    its reply whose ids differ in their fields: the CyberGear's parameter
    read carries the motor id in bits 7..0 going out, 15..8 coming back).
    Each key given replaces the message's own for received frames."""

    addressing: AddressingSpec | None = None
    id_fields: dict[str, IdFieldSpec] | None = None


_BROADCAST_KEYS = ("period_ms", "stale_after_cycles")
_QUERY_KEYS = ("request", "remote", "payload", "rate_hz", "timeout_ms", "retries")


class FeedbackSpec(_Strict):
    """A stream of frames the device sends: one DBC message (or the frames of
    it whose signals equal ``match``), of a ``kind``:

    - ``reply``: the answer to a command (or action) naming this stream in its
      ``reply``; its freshness comes from the type's ``policy`` (stale and lost
      timeouts, ``max_missed`` replies in a row).
    - ``broadcast``: sent on the device's own timer, every ``period_ms``
      (default: the DBC's ``GenMsgCycleTime``); stale after
      ``stale_after_cycles`` periods, or ``stale_timeout_ms``.
    - ``query``: the host asks, outside the control path, by a data frame of
      ``request`` (its signals set from ``payload``) or with ``remote: true`` a
      remote (RTR) frame on this message's wire id; the answer is the first
      frame whose signals equal ``match`` within ``timeout_ms``, else the query
      is retried ``retries`` times, then counted as failed (a missed reply of
      this stream). ``rate_hz`` repeats it; ``None`` asks once, at activation.

    ``health`` says whether the stream's freshness counts in the device's
    health (and so in its ``on_stale`` policy). By default replies and
    broadcasts count; queries count only on a device that has no other kind
    (a diagnostic read that goes stale does not disable a motor).
    """

    message: str
    kind: StreamKind
    match: dict[str, SignalValue | ParameterRef] = Field(default_factory=dict)
    health: bool | None = None
    stale_timeout_ms: Ms | None = None
    # broadcast
    period_ms: Ms | None = None
    stale_after_cycles: float = Field(default=3.0, gt=1, le=1000)
    # query
    request: str | None = None
    remote: bool = False
    payload: dict[str, SignalValue | ParameterRef] = Field(default_factory=dict)
    rate_hz: Hz | None = None
    timeout_ms: Ms = 50.0
    retries: int = Field(default=2, ge=0, le=100)

    @model_validator(mode="after")
    def _kind_keys(self) -> FeedbackSpec:
        given = self.model_fields_set
        foreign = {
            "reply": (*_BROADCAST_KEYS, *_QUERY_KEYS),
            "broadcast": _QUERY_KEYS,
            "query": (*_BROADCAST_KEYS, "stale_timeout_ms"),
            "event": (*_BROADCAST_KEYS, *_QUERY_KEYS, "stale_timeout_ms"),
        }[self.kind]
        wrong = sorted(k for k in foreign if k in given)
        if wrong:
            raise LocatedValueError(f"{', '.join(map(repr, wrong))}: not a key of a {self.kind!r} "
                                    f"stream", (wrong[0],))
        if self.kind == "query":
            if self.remote == (self.request is not None):
                raise LocatedValueError("a query stream is either remote: true (an RTR frame on the "
                                        "message's id) or has a 'request' message, not both or "
                                        "neither", ("remote" if "remote" in given else "request",))
            if self.remote and self.payload:
                raise LocatedValueError("a remote query carries no payload", ("payload",))
        if self.kind == "event" and self.health:
            raise LocatedValueError("an event stream is never expected, so its freshness cannot "
                                    "count for health (a 'reply' or 'broadcast' stream can)",
                                    ("health",))
        return self

    @property
    def counts_for_health_default(self) -> bool:
        """Whether the kind counts in the device's health when ``health`` is unset
        (queries: decided by the device type, see the class docstring; events
        never)."""
        return self.kind not in ("query", "event")


class CommandSpec(_Strict):
    """A message the control loop sends: its command interfaces (those whose
    ``command`` is this one, or that name one of its signals), fixed values
    for other ``signals``, the ``reply`` stream it expects (a ``reply``
    feedback stream) or ``None`` (fire and forget: nothing is owed), and
    ``rate_hz``, the most it is sent (a divider of the loop rate; ``None``:
    every cycle the device commands). A signal's value may be a device
    parameter's (``{parameter: host_id}``); a signal may be an id field."""

    message: str
    reply: str | None = None
    rate_hz: Hz | None = None
    signals: dict[str, SignalValue | ParameterRef] = Field(default_factory=dict)


class ActionSpec(_Strict):
    """A named frame: DBC message ``message`` with ``signals`` set (the others
    0 raw; on a payload-addressed message the node signal is the node id), or
    a ``raw`` payload (hex, up to 8 bytes, or 64 on a CAN FD message) on that
    message's wire id. ``reply`` names the stream the device answers it on, if
    it does (so a missed answer counts). A signal may be an id field, its
    value a device parameter's (``{parameter: host_id}``)."""

    message: str
    signals: dict[str, SignalValue | ParameterRef] = Field(default_factory=dict)
    raw: str | None = None
    reply: str | None = None

    @field_validator("raw")
    @classmethod
    def _hex(cls, value: str | None) -> str | None:
        if value is not None and not _HEX.match(value.replace(" ", "")):
            raise ValueError(f"expected hex bytes (up to 64), got {value!r}")
        return value

    @model_validator(mode="after")
    def _one_kind(self) -> ActionSpec:
        if self.raw is not None and self.signals:
            raise ValueError("an action is a raw payload or signal values, not both")
        return self

    def raw_bytes(self) -> bytes | None:
        """The raw payload's bytes, or ``None`` for an action of signal values."""
        return None if self.raw is None else bytes.fromhex(self.raw.replace(" ", ""))


_SCALE_BOUND = 1e12
_TOKEN = re.compile(r"\s*(?:(pi)|(\d+(?:\.\d*)?(?:[eE][-+]?\d+)?|\.\d+(?:[eE][-+]?\d+)?))\s*")


def _scale_value(value: Any) -> Any:
    """A scale or offset as written: a number, or a product and quotient of
    numbers and ``pi`` (``pi/180``, ``2*pi``, ``0.01*pi/180``), so units are
    written as what they are rather than as 0.017453292519943295."""
    if not isinstance(value, str):
        return value
    text = value.strip()
    sign = -1.0 if text.startswith("-") else 1.0
    result, op, pos = sign, "*", 1 if text[:1] in "+-" and text else 0
    while True:
        match = _TOKEN.match(text, pos)
        if match is None or match.end() == pos:
            raise ValueError(f"expected a number or a product/quotient of numbers and pi "
                             f"(e.g. pi/180, 2*pi), found {value!r}")
        number = math.pi if match.group(1) else float(match.group(2))
        if op == "/" and number == 0:
            raise ValueError(f"expected no division by 0, found {value!r}")
        result = result * number if op == "*" else result / number
        pos = match.end()
        if pos == len(text):
            return result
        op = text[pos]
        if op not in "*/":
            raise ValueError(f"expected '*' or '/' at {text[pos:]!r} in {value!r}")
        pos += 1


def _nonzero(value: float) -> float:
    if value == 0 or not abs(value) >= 1 / _SCALE_BOUND:
        raise ValueError(f"expected a scale of magnitude {1 / _SCALE_BOUND:g} .. "
                         f"{_SCALE_BOUND:g}, found {value}")
    return value


Scale = Annotated[float, BeforeValidator(_scale_value), Field(ge=-_SCALE_BOUND, le=_SCALE_BOUND),
                  AfterValidator(_nonzero)]
"""An interface's scale: a non-zero factor (see :class:`StateInterfaceSpec`)."""
Offset = Annotated[float, BeforeValidator(_scale_value), Field(ge=-_SCALE_BOUND, le=_SCALE_BOUND)]
"""An interface's offset, in the interface's unit."""


class InterfaceScale(_Strict):
    """An interface's ``scale`` and ``offset`` (``interface = signal * scale +
    offset``), as a device's configuration gives them over its type's: a
    constant of the device itself, such as a motor's torque constant."""

    scale: Scale = 1.0
    offset: Offset = 0.0


class StateInterfaceSpec(_Strict):
    """A state interface backed by one DBC signal of a feedback stream.

    ``stream`` names the stream (default: the streams of the only message
    that has ``signal``), or a list of streams (of one message or several,
    each with ``signal``): the interface is then fed by each, the newest
    frame winning (a motor's running and reset feedback; a position in the
    reply and in a register read). ``optional``: the signal may be missing
    from short frames (some firmware omits trailing bytes); the previous
    value is kept then. The signal may be an id field.

    ``scale`` and ``offset`` turn the signal's physical value (the DBC's, in
    the DBC's unit) into the interface's: ``interface = signal * scale +
    offset`` (degrees to radians: ``scale: pi/180``; turns: ``2*pi``). The
    DBC's limits stay the signal's: a frame is judged in signal units.
    """

    signal: str
    scope: Scope = "joint"
    optional: bool = False
    stream: str | tuple[str, ...] | None = None
    scale: Scale = 1.0
    offset: Offset = 0.0
    unit: str | None = Field(default=None, min_length=1, max_length=_UNIT_MAX)
    """The interface's unit (``rad``, ``V``, ``°C``); unset: ``rad``,
    ``rad/s`` and ``N·m`` for a joint's position, velocity and effort, else
    the DBC signal's unit (see :func:`canplug.device_build.interface_unit`)."""

    @field_validator("stream")
    @classmethod
    def _streams_given(cls, value: str | tuple[str, ...] | None) -> str | tuple[str, ...] | None:
        if isinstance(value, tuple):
            if not value:
                raise ValueError("expected one stream or a list of streams, found an empty list")
            if len(set(value)) != len(value):
                raise ValueError(f"expected each stream once, found {list(value)}")
        return value

    @property
    def streams(self) -> tuple[str, ...]:
        """The streams named by ``stream`` (empty: the default)."""
        if self.stream is None:
            return ()
        return (self.stream,) if isinstance(self.stream, str) else self.stream

    @property
    def scaled(self) -> bool:
        """Whether the interface is not the signal's value as it is."""
        return self.scale != 1.0 or self.offset != 0.0


class CommandInterfaceSpec(_Strict):
    """A command interface backed by one DBC signal of a command message.

    ``command`` names the command (default: the only command whose message
    has ``signal``). ``default`` is the value used while the controller never
    set the interface; ``None`` makes it required: until it is set, the
    command is not sent.

    ``scale`` and ``offset`` are those of :class:`StateInterfaceSpec`, the
    same way round: ``interface = signal * scale + offset``, so the signal
    sent is ``(interface - offset) / scale``. The signal's DBC limits clamp
    (or, with ``out_of_range: reject``, refuse) that signal value; a
    ``default``, the ``zero_command`` and a device's ``command_defaults``
    are interface values.
    """

    signal: str
    scope: Scope = "joint"
    default: SignalValue | None = None
    command: str | None = None
    scale: Scale = 1.0
    offset: Offset = 0.0
    unit: str | None = Field(default=None, min_length=1, max_length=_UNIT_MAX)
    """The interface's unit, as :attr:`StateInterfaceSpec.unit`."""

    @property
    def scaled(self) -> bool:
        """Whether the signal is not the interface's value as it is."""
        return self.scale != 1.0 or self.offset != 0.0


class FaultSpec(_Strict):
    """A signal whose value names device-reported faults.

    ``kind: code``: the value is one fault code, 0 for none; ``bitmask``:
    each set bit is a fault flag, several at once. ``names`` maps a code (or a
    bit's value, 1 << n) to its name; by default the DBC signal's value table
    (``VAL_``). ``stream`` names the feedback stream carrying it (default:
    the only one whose message has the signal). A value becomes the device's
    fault only after ``confirm`` consecutive frames carry it (and clears the
    same way), so one corrupt frame raises no fault event. Codes and masks
    are the signal's raw values (what its value table is keyed by), whatever
    scale the DBC gives it. ``ok_codes`` (``kind: code``): the codes that are
    no fault, 0 by default.
    """

    signal: str
    kind: FaultKind = "code"
    names: dict[int, str] = Field(default_factory=dict)
    stream: str | None = None
    confirm: int | None = Field(default=None, ge=1, le=1000)
    """Frames in a row that confirm a value: by default 2, and 1 on an event
    stream (sent once per event: a second frame may never come)."""
    ok_codes: tuple[int, ...] = (0,)
    """``kind: code``: the codes that are no fault (a state field's 0 disabled
    and 1 enabled, say); every other code is one. By default only 0."""

    @model_validator(mode="after")
    def _ok_codes_of_codes(self) -> FaultSpec:  # (and the default of confirm: see confirm_for)
        if "ok_codes" in self.model_fields_set and self.kind != "code":
            raise LocatedValueError("'ok_codes' is only for kind: code (a bit mask's 0 is its "
                                    "only no-fault value)", ("ok_codes",))
        return self


    def confirm_for(self, event: bool) -> int:
        """``confirm``, or its default for a fault carried by an event stream
        (``event``: 1) or by any other (2)."""
        if self.confirm is not None:
            return self.confirm
        return 1 if event else 2


class SignalRange(_Strict):
    """A linear map of an integer signal over its whole raw range: the lowest
    raw value (0 unsigned, ``-2**(n-1)`` signed) is ``minimum``, the highest
    (``2**n - 1``, ``2**(n-1) - 1``) is ``maximum`` (the MIT-protocol
    convention): scale ``(maximum - minimum) / (2**n - 1)``. A range that
    restates the DBC's own mapping (the same limits, the DBC's scale and
    offset this one's up to the digits the DBC wrote) keeps the DBC's numbers
    exactly, so frames are those cantools makes of the DBC."""

    minimum: float = Field(ge=-1e12, le=1e12)
    maximum: float = Field(ge=-1e12, le=1e12)

    @model_validator(mode="after")
    def _ordered(self) -> SignalRange:
        if not self.maximum > self.minimum:
            raise ValueError(
                f"expected maximum > minimum, got minimum={self.minimum}, maximum={self.maximum}"
            )
        return self


class SimStatusSpec(_Strict):
    """A signal of the device's feedback that reports its lifecycle: the
    value it carries while enabled and while disabled (Damiao's state
    nibble: 1 and 0). A fault of the simulator's ``fault`` schedule on the
    same signal reports its code instead."""

    signal: str
    enabled: SignalValue
    disabled: SignalValue


JointQuantity = Literal["position", "velocity", "effort", "temperature"]
"""What a simulated joint reports."""

EventTrigger = Literal["fault", "status"]
"""When the generic simulator sends an event stream: its fault code changes,
or it is enabled or disabled."""


class TypeSimSpec(_Strict):
    """What the generic simulator cannot derive from a device type's roles:
    its control law. Each key names one of the type's command interfaces.

    - ``kp`` and ``kd`` (both): the MIT law, ``torque = kp (position -
      p) + kd (velocity - v) + effort`` on a rigid joint (``position``,
      ``velocity`` and ``effort`` the targets and feed-forward torque, each
      optional);
    - else ``position``: a position target the drive's own loop reaches
      through a first-order lag (the device's ``sim.lag_ms``);
    - else ``velocity``: a velocity target reached the same way, the
      position its integral;
    - else ``effort``: a torque driving the joint (inertia, damping).

    Without a ``sim:`` section these come from the interfaces' names
    (ros2_control's ``position``, ``velocity``, ``effort``, and ``kp`` /
    ``kd``); with one, exactly what it says. The model reports its joint on
    the state interfaces ``position``, ``velocity``, ``effort`` and
    ``temperature`` (in their declared units).

    ``status``: a signal that reports the lifecycle (see
    :class:`SimStatusSpec`). ``fault``: the fault (a key of ``faults``), or
    the list of faults, the device's ``sim.fault`` schedule sets (default:
    the first fault); an id field's fault bits like a payload's.
    ``events``: event stream -> its trigger, when the model sends it:
    ``fault`` (the schedule's fault code changes), ``status`` (the device
    is enabled or disabled).
    ``zero``: actions that make the current position the zero. ``values``:
    constant values of state interfaces the model cannot know (a supply
    voltage, a firmware version), in their units. ``states``: other state
    interfaces that report one of the joint's quantities (a finer position
    read by query: ``{fine_position: position}``).

    Enabling and disabling are the type's lifecycle roles, never action
    names: the ``on_activate`` and ``on_recover`` actions enable the joint,
    the ``on_deactivate`` and ``on_watchdog`` ones disable it; a type with
    no enabling action is enabled by its commands (a drive whose control
    commands start its loop)."""

    position: str | None = None
    velocity: str | None = None
    effort: str | None = None
    kp: str | None = None
    kd: str | None = None
    status: SimStatusSpec | None = None
    fault: str | tuple[str, ...] | None = None
    events: dict[str, EventTrigger] = Field(default_factory=dict)
    zero: tuple[str, ...] = ()
    values: dict[str, SignalValue] = Field(default_factory=dict)
    states: dict[str, JointQuantity] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _gains_in_pairs(self) -> TypeSimSpec:
        if (self.kp is None) != (self.kd is None):
            raise LocatedValueError("the MIT law takes both gains: 'kp' and 'kd', or neither",
                                    ("kd" if self.kd is None else "kp",))
        return self

    @property
    def faults(self) -> tuple[str, ...]:
        """The faults named by ``fault`` (empty: the default)."""
        if self.fault is None:
            return ()
        return (self.fault,) if isinstance(self.fault, str) else self.fault

    @property
    def law(self) -> Literal["mit", "position", "velocity", "effort"] | None:
        """The control law the keys give (``None``: no joint to simulate)."""
        if self.kp is not None:
            return "mit"
        if self.position is not None:
            return "position"
        if self.velocity is not None:
            return "velocity"
        return "effort" if self.effort is not None else None

    def targets(self) -> dict[str, str]:
        """The law's role -> command interface, for the keys given."""
        return {role: name for role in ("position", "velocity", "effort", "kp", "kd")
                if (name := getattr(self, role)) is not None}


OnStale = Literal["hold", "zero", "disable", "error"]
"""What a device does while its feedback is not ``ok``: ``hold`` keeps sending
the controller's command; ``zero`` sends the device type's zero command
instead; ``disable`` sends its ``on_deactivate`` actions instead (a safe
keep-alive the device may answer), and its ``on_recover`` actions once it
recovers; ``error`` holds and makes ``read()`` return ``ERROR``."""

FeedbackOutOfRange = Literal["accept", "reject"]
"""A decoded feedback value outside its signal's DBC range: counted
(``out_of_range_rx``) and ``accept``-ed, or ``reject``-ed as malformed (the
frame refreshes nothing)."""


class PolicySpec(_Strict):
    """Freshness and safety defaults of a device type; a device may override.

    ``max_missed``: consecutive expected replies that may be missing before the
    device is stale (``None``: never by count). ``max_late``: consecutive
    replies that may come late (after the next command that owes one went
    out: they answer an older command, the feedback is a cycle old) before
    the device is stale (``None``: never by lateness); a device whose
    replies come in time is never late, so the default changes nothing for
    it. ``recover_after``: consecutive good frames that bring a stale or
    lost device back to ok.
    """

    stale_timeout_ms: Ms = 20.0
    lost_timeout_ms: Ms = 500.0
    max_missed: int | None = Field(default=3, ge=1, le=1_000_000)
    max_late: int | None = Field(default=3, ge=1, le=1_000_000)
    recover_after: int = Field(default=3, ge=1, le=1_000_000)
    on_stale: OnStale = "hold"
    feedback_out_of_range: FeedbackOutOfRange = "accept"

    @model_validator(mode="after")
    def _ordered(self) -> PolicySpec:
        if self.lost_timeout_ms < self.stale_timeout_ms:
            raise ValueError(
                "expected lost_timeout_ms >= stale_timeout_ms, got "
                f"lost_timeout_ms={self.lost_timeout_ms}, stale_timeout_ms={self.stale_timeout_ms}"
            )
        return self


OLD_SCHEMA_KEYS: dict[str, str] = {
    "pattern": "roles are per message now: 'feedback' streams (kind reply, broadcast or query) "
               "and 'commands'",
    "messages": "'commands' (command: ...) and 'feedback' (kind: reply)",
    "broadcasts": "'feedback' streams of kind broadcast",
    "queries": "'feedback' streams of kind query",
    "special_frames": "'actions' with a raw payload",
    "safe_frames": "'on_watchdog' (action names)",
    "fault_interface": "'faults' (name: {signal: ...})",
    "fault_codes": "'faults' (name: {signal: ..., names: ...})",
}
"""Keys of the schema before per-message roles, and where each went."""


class DeviceTypeSpec(_Strict):
    """The declarative part of a device type (see the module docstring).

    ``addressing`` applies to every DBC message the type uses, unless
    ``message_addressing`` gives one its own. ``signal_ranges`` keys are
    ``"Message.signal"``; they replace the DBC's scale and offset for that
    integer signal (e.g. per-model velocity ranges). ``dbc_encoding`` is the
    DBC file's text encoding (default: UTF-8, else cp1252, as CANdb++ writes).

    Lifecycle and safety, each a list of action names: ``on_activate`` (sent
    by ``activate()``), ``on_deactivate`` (``deactivate()``, and each cycle
    while policy ``disable`` holds the device), ``on_watchdog`` (after the
    zero command, when the command watchdog fires), ``on_fault`` (once, when
    a fault is confirmed), ``on_recover`` (re-enabling: after the watchdog,
    and when a device held by policy ``disable`` recovers; default: the
    ``on_activate`` actions).

    ``zero_command`` (command interface values) is what policy ``zero`` and
    the command watchdog send. ``sim_model`` names the simulator model
    (canplug's ``actuator``, ``imu``, ``power_board``, or one a plugin adds
    through the ``canplug_sim_models`` hook), or ``None``.
    """

    name: str
    description: str = ""
    dbc: Path
    dbc_encoding: str | None = None
    addressing: AddressingSpec | None = None
    message_addressing: dict[str, AddressingSpec] = Field(default_factory=dict)
    id_fields: dict[str, dict[str, IdFieldSpec]] = Field(default_factory=dict)
    """DBC message -> the fields of its arbitration id (see :class:`IdFieldSpec`)."""
    received: dict[str, ReceivedSpec] = Field(default_factory=dict)
    """DBC message -> the addressing and id fields of the frames of it the
    device sends, where they differ from the host's (see :class:`ReceivedSpec`)."""
    parameters: dict[str, ParameterSpec] = Field(default_factory=dict)
    """Device parameters (see :class:`ParameterSpec`): name -> default and range."""
    feedback: dict[str, FeedbackSpec] = Field(default_factory=dict)
    commands: dict[str, CommandSpec] = Field(default_factory=dict)
    actions: dict[str, ActionSpec] = Field(default_factory=dict)
    max_queries_in_flight: int = Field(default=1, ge=1, le=64)
    state_interfaces: dict[str, StateInterfaceSpec] = Field(default_factory=dict)
    command_interfaces: dict[str, CommandInterfaceSpec] = Field(default_factory=dict)
    signal_ranges: dict[str, SignalRange] = Field(default_factory=dict)
    on_activate: tuple[str, ...] = ()
    on_deactivate: tuple[str, ...] = ()
    on_watchdog: tuple[str, ...] = ()
    on_fault: tuple[str, ...] = ()
    on_recover: tuple[str, ...] | None = None
    policy: PolicySpec = PolicySpec()
    zero_command: dict[str, SignalValue] = Field(default_factory=dict)
    faults: dict[str, FaultSpec] = Field(default_factory=dict)
    sim_model: str | None = None
    state_interface_aliases: dict[str, str] = Field(default_factory=dict)
    """Old local names of state interfaces that still work, each mapped to
    its new name (``orientation_x: orientation.x``): a lookup by the old
    name (``CanSystem.get_state``, ``state_handle``, ``canplug plot
    --signals``) gets the new interface, with one warning per name. Kept for
    one release after a rename."""
    sim: TypeSimSpec | None = None
    """What the generic simulator cannot derive (the control law, a status
    signal, ...): see :class:`TypeSimSpec`."""
    every_frame: bool = False
    """Whether the device must see every frame it sends, even the older ones a
    drain finds behind a newer frame of the same id (events, counters kept by
    the plugin); by default only the newest is decoded (``rx.coalesce``)."""

    @model_validator(mode="before")
    @classmethod
    def _old_schema(cls, data: Any) -> Any:
        if isinstance(data, Mapping):
            old = [key for key in OLD_SCHEMA_KEYS if key in data]
            if old:
                moved = "; ".join(f"{key!r} -> {OLD_SCHEMA_KEYS[key]}" for key in old)
                raise LocatedValueError(f"device type {data.get('name', '?')!r} uses the schema "
                                        f"before per-message roles: {moved} (see "
                                        f"docs/writing-a-plugin.md, 'Migrating a device type')",
                                        (old[0],))
        return data

    @field_validator("name")
    @classmethod
    def _name(cls, value: str) -> str:
        return _identifier(value)

    @model_validator(mode="after")
    def _consistent(self) -> DeviceTypeSpec:
        for group, names in (("feedback", self.feedback), ("commands", self.commands),
                             ("actions", self.actions), ("faults", self.faults),
                             ("parameters", self.parameters)):
            for name in names:
                if not _NAME.match(name):
                    raise LocatedValueError(f"{group} name: expected an identifier "
                                            f"([A-Za-z_][A-Za-z0-9_]*), got {name!r}", (group, name))
        interface_groups: tuple[tuple[str, Iterable[str]], ...] = (
            ("state_interfaces", self.state_interfaces),
            ("command_interfaces", self.command_interfaces),
            ("state_interface_aliases", self.state_interface_aliases))
        for group, interface_names in interface_groups:
            for name in interface_names:
                if not _INTERFACE.match(name):
                    raise LocatedValueError(f"{group} name: expected an identifier, or identifiers "
                                            f"joined by dots (orientation.x), got {name!r}",
                                            (group, name))
        for old, new in self.state_interface_aliases.items():
            if old in self.state_interfaces:
                raise LocatedValueError(f"alias {old!r} is also a state interface of the type; "
                                        f"expected an old name no interface has now",
                                        ("state_interface_aliases", old))
            if new not in self.state_interfaces:
                raise LocatedValueError(f"expected a state interface of the type "
                                        f"({sorted(self.state_interfaces)}), got {new!r}",
                                        ("state_interface_aliases", old))
        for event in ("on_activate", "on_deactivate", "on_watchdog", "on_fault", "on_recover"):
            for index, action in enumerate(getattr(self, event) or ()):
                if action not in self.actions:
                    raise LocatedValueError(f"expected an action of the type ({sorted(self.actions)}), "
                                            f"got {action!r}", (event, index))
        for group, items in (("commands", self.commands), ("actions", self.actions)):
            for name, item in items.items():
                if item.reply is None:
                    continue
                stream = self.feedback.get(item.reply)
                if stream is None or stream.kind != "reply":
                    replies = sorted(n for n, s in self.feedback.items() if s.kind == "reply")
                    found = (f"{item.reply!r}, a {stream.kind} stream" if stream is not None
                             else f"{item.reply!r}, no stream of the type")
                    raise LocatedValueError(f"expected a feedback stream of kind reply "
                                            f"({replies or 'none declared'}), found {found}",
                                            (group, name, "reply"))
        for name, iface in self.state_interfaces.items():
            for index, stream_name in enumerate(iface.streams):
                if stream_name not in self.feedback:
                    where: tuple[str | int, ...] = ("state_interfaces", name, "stream")
                    if isinstance(iface.stream, tuple):
                        where = (*where, index)
                    raise LocatedValueError(f"expected a feedback stream ({sorted(self.feedback)}), "
                                            f"got {stream_name!r}", where)
        for name, ciface in self.command_interfaces.items():
            if ciface.command is not None and ciface.command not in self.commands:
                raise LocatedValueError(f"expected a command ({sorted(self.commands)}), got "
                                        f"{ciface.command!r}", ("command_interfaces", name, "command"))
        if self.command_interfaces and not self.commands:
            raise LocatedValueError("command_interfaces need a command message: add 'commands'",
                                    ("command_interfaces",))
        if self.state_interfaces and not self.feedback:
            raise LocatedValueError("state_interfaces need a feedback stream: add 'feedback'",
                                    ("state_interfaces",))
        for name, fault in self.faults.items():
            if fault.stream is not None and fault.stream not in self.feedback:
                raise LocatedValueError(f"expected a feedback stream ({sorted(self.feedback)}), "
                                        f"got {fault.stream!r}", ("faults", name, "stream"))
        unknown = sorted(set(self.zero_command) - set(self.command_interfaces))
        if unknown:
            raise LocatedValueError(f"expected command interfaces ({sorted(self.command_interfaces)}), "
                                    f"got {unknown}", ("zero_command", unknown[0]))
        if self.sim is not None:
            self._check_sim(self.sim)
        self._check_id_fields()
        self._check_parameter_refs()
        return self

    def _check_id_fields(self) -> None:
        """Id fields have identifier names, lie in distinct bits, and name
        declared parameters; ``received`` names messages of a stream."""
        layouts: list[tuple[tuple[str | int, ...], dict[str, IdFieldSpec]]] = [
            (("id_fields", message), fields) for message, fields in self.id_fields.items()]
        layouts += [(("received", message, "id_fields"), own.id_fields)
                    for message, own in self.received.items() if own.id_fields is not None]
        for where, fields in layouts:
            taken: dict[str, int] = {}
            for name, spec in fields.items():
                if not _NAME.match(name):
                    raise LocatedValueError(f"id field name: expected an identifier "
                                            f"([A-Za-z_][A-Za-z0-9_]*), got {name!r}", (*where, name))
                for other, bits in taken.items():
                    if bits & spec.mask:
                        raise LocatedValueError(
                            f"id field {name!r} (bits {spec.lsb + spec.width - 1}..{spec.lsb}) "
                            f"overlaps id field {other!r}; expected each bit of the id in one "
                            f"field", (*where, name, "lsb"))
                taken[name] = spec.mask
                if spec.parameter is not None and spec.parameter not in self.parameters:
                    raise LocatedValueError(f"expected a parameter of the type "
                                            f"({sorted(self.parameters) or 'none declared'}), got "
                                            f"{spec.parameter!r}", (*where, name, "parameter"))
        received = {s.message for s in self.feedback.values()}
        for message in self.received:
            if message not in received:
                raise LocatedValueError(f"expected a message a feedback stream receives "
                                        f"({sorted(received) or 'none'}), found {message!r}",
                                        ("received", message))

    def _check_parameter_refs(self) -> None:
        """Every ``{parameter: name}`` signal value names a declared parameter."""
        places: list[tuple[tuple[str | int, ...], Mapping[str, float | ParameterRef]]] = []
        places += [(("commands", n, "signals"), c.signals) for n, c in self.commands.items()]
        places += [(("actions", n, "signals"), a.signals) for n, a in self.actions.items()]
        for name, stream in self.feedback.items():
            places += [(("feedback", name, "payload"), stream.payload),
                       (("feedback", name, "match"), stream.match)]
        for where, values in places:
            for signal, value in values.items():
                if isinstance(value, ParameterRef) and value.parameter not in self.parameters:
                    raise LocatedValueError(f"expected a parameter of the type "
                                            f"({sorted(self.parameters) or 'none declared'}), got "
                                            f"{value.parameter!r}", (*where, signal, "parameter"))

    def _check_sim(self, sim: TypeSimSpec) -> None:
        """Every name of the ``sim:`` section is one of the type's."""
        for role, name in sim.targets().items():
            if name not in self.command_interfaces:
                raise LocatedValueError(f"expected a command interface of the type "
                                        f"({sorted(self.command_interfaces)}), got {name!r}",
                                        ("sim", role))
        for index, fault in enumerate(sim.faults):
            if fault not in self.faults:
                raise LocatedValueError(f"expected a fault of the type ({sorted(self.faults)}), got "
                                        f"{fault!r}", ("sim", "fault") if isinstance(sim.fault, str)
                                        else ("sim", "fault", index))
        for stream in sim.events:
            events = sorted(n for n, s in self.feedback.items() if s.kind == "event")
            if self.feedback.get(stream) is None or self.feedback[stream].kind != "event":
                raise LocatedValueError(f"expected an event stream of the type ({events or 'none'}), "
                                        f"got {stream!r}", ("sim", "events", stream))
        for index, action in enumerate(sim.zero):
            if action not in self.actions:
                raise LocatedValueError(f"expected an action of the type ({sorted(self.actions)}), "
                                        f"got {action!r}", ("sim", "zero", index))
        for name in (*sim.values, *sim.states):
            if name not in self.state_interfaces:
                raise LocatedValueError(f"expected a state interface of the type "
                                        f"({sorted(self.state_interfaces)}), got {name!r}",
                                        ("sim", "values" if name in sim.values else "states", name))

    def sim_hints(self) -> TypeSimSpec:
        """The ``sim:`` section, or without one what the interfaces' names
        say (``position``, ``velocity``, ``effort``, ``kp`` and ``kd``)."""
        if self.sim is not None:
            return self.sim
        def named(role: str) -> str | None:
            return role if role in self.command_interfaces else None

        gains = named("kp") is not None and named("kd") is not None
        return TypeSimSpec(position=named("position"), velocity=named("velocity"),
                           effort=named("effort"), kp="kp" if gains else None,
                           kd="kd" if gains else None)

    @property
    def recover_actions(self) -> tuple[str, ...]:
        """The actions that re-enable the device: ``on_recover``, else ``on_activate``."""
        return self.on_activate if self.on_recover is None else self.on_recover

    def actions_for(self, event: LifecycleEvent) -> tuple[str, ...]:
        """The action names sent for ``event``."""
        if event == "recover":
            return self.recover_actions
        names: tuple[str, ...] = getattr(self, f"on_{event}")
        return names

    def addressing_of(self, message: str, *, received: bool = False) -> AddressingSpec | None:
        """The addressing of DBC message ``message``: its own, else the type's
        (of the frames the device sends, ``received``: their own first)."""
        if received:
            own = self.received.get(message)
            if own is not None and own.addressing is not None:
                return own.addressing
        return self.message_addressing.get(message, self.addressing)

    def id_fields_of(self, message: str, *, received: bool = False) -> dict[str, IdFieldSpec]:
        """The id fields of DBC message ``message`` (of the frames the device
        sends, ``received``: their own, when given)."""
        if received:
            own = self.received.get(message)
            if own is not None and own.id_fields is not None:
                return own.id_fields
        return self.id_fields.get(message, {})

    def messages_used(self) -> set[str]:
        """Every DBC message the type names, in any role."""
        names = {s.message for s in self.feedback.values()}
        names.update(s.request for s in self.feedback.values() if s.request is not None)
        names.update(c.message for c in self.commands.values())
        names.update(a.message for a in self.actions.values())
        return names

    def stream_counts_for_health(self, name: str) -> bool:
        """Whether stream ``name``'s freshness counts in the device's health:
        by default broadcasts and the replies to commands do; the answers to
        actions alone (an echo) and queries do not, unless the device has
        nothing else."""
        stream = self.feedback[name]
        if stream.kind == "event":
            return False  # never expected (its spec refuses health: true)
        if stream.health is not None:
            return stream.health
        if self.owed_by_actions_only(name):
            return False
        if stream.kind != "query":
            return True
        return all(s.kind in ("query", "event") for s in self.feedback.values())

    def owed_by_actions_only(self, name: str) -> bool:
        """Whether reply stream ``name`` answers actions and no command: it is
        owed something only when an action goes out (an echo, set-zero's new
        offset), so it is judged by those answers alone, never for being quiet."""
        stream = self.feedback[name]
        return (stream.kind == "reply" and not any(c.reply == name for c in self.commands.values())
                and any(a.reply == name for a in self.actions.values()))

    @property
    def summary(self) -> str:
        """Its roles in a few words, e.g. ``reply + 2 broadcast + 3 query; 1
        command with reply, 2 fire-and-forget; 4 actions``."""
        kinds: dict[str, int] = {}
        for stream in self.feedback.values():
            kinds[stream.kind] = kinds.get(stream.kind, 0) + 1
        rx = " + ".join(f"{n} {k}" if n > 1 else k for k, n in kinds.items()) or "no feedback"
        with_reply = sum(c.reply is not None for c in self.commands.values())
        parts = []
        if with_reply:
            parts.append(f"{with_reply} command{'s' if with_reply > 1 else ''} with reply")
        if len(self.commands) - with_reply:
            parts.append(f"{len(self.commands) - with_reply} fire-and-forget")
        tx = ", ".join(parts) or "no commands"
        return f"{rx}; {tx}; {len(self.actions)} action{'s' if len(self.actions) != 1 else ''}"


