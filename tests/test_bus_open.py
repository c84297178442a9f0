"""Opening a python-can bus: any failure is one TransportError line, python-can's
own log lines folded into it; and check_bus_arguments, which tells at config
time whether the backend takes the arguments, without opening anything."""

from __future__ import annotations

import logging
import subprocess
import sys
import textwrap
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from canplug.bus_open import BusArgumentProblem, check_bus_arguments, open_python_can_bus
from canplug.errors import TransportError

log = logging.getLogger("can.canplug_test")


class _Backend(can.BusABC):
    """A test backend: sends nowhere."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass


class LoudFailingBus(_Backend):
    """Logs through python-can's logger, then fails, as kvaser or slcan do."""

    def __init__(self, channel: Any, **kwargs: Any) -> None:
        log.warning("You won't be able to use this backend without its driver!")
        log.info("an info line: not folded, logged as usual")
        raise can.CanInitializationError("no adapter found")


class BuggyBus(_Backend):
    """Raises what no python-can caller expects (kvaser's NameError, a KeyError)."""

    def __init__(self, channel: Any, **kwargs: Any) -> None:
        raise KeyError("driver_handle")


class HalfBuiltBus(_Backend):
    """Fails after BusABC.__init__: python-can's __del__ then logs "was not properly
    shut down" (as neousys does)."""

    def __init__(self, channel: Any, **kwargs: Any) -> None:
        super().__init__(channel, **kwargs)
        raise can.CanInitializationError("driver missing")


class BusyNeighbourBus(_Backend):
    """While it fails to open, another thread logs through python-can."""

    def __init__(self, channel: Any, **kwargs: Any) -> None:
        other = threading.Thread(target=lambda: log.warning("from another thread"))
        other.start()
        other.join()
        raise can.CanInitializationError("no adapter found")


class LoudOpeningBus(_Backend):
    """Logs a warning and opens."""

    def __init__(self, channel: Any, **kwargs: Any) -> None:
        log.warning("timestamps are relative to boot time")
        super().__init__(channel, **kwargs)


class StrictBus(_Backend):
    """A backend that takes no keyword arguments beyond its own."""

    def __init__(self, channel: Any, serial_number: str, bitrate: int = 500_000,
                 can_filters: Any = None) -> None:
        super().__init__(channel, can_filters=can_filters)


class NoChannelBus(_Backend):
    """A backend whose constructor has no place for a channel."""

    def __init__(self, *, bitrate: int = 500_000) -> None:
        super().__init__("default")


@pytest.fixture
def backends(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Iterator[None]:
    """Test backends registered as python-can interfaces, as an entry point would."""
    import can.interfaces
    import can.util

    module = tmp_path / "canplug_test_backend.py"
    module.write_text(textwrap.dedent("""
        import logging
        import can
        logging.getLogger("can.canplug_test").warning("Vendor canlib is unavailable.")

        class ImportNoteBus(can.BusABC):
            def __init__(self, channel, **kwargs):
                raise NameError("name 'canGetNumberOfChannels' is not defined")

            def send(self, msg, timeout=None):
                pass
    """), encoding="utf-8")
    monkeypatch.syspath_prepend(str(tmp_path))
    here = __name__
    names = {"t_loud": (here, "LoudFailingBus"), "t_buggy": (here, "BuggyBus"),
             "t_half": (here, "HalfBuiltBus"), "t_neighbour": (here, "BusyNeighbourBus"),
             "t_opens": (here, "LoudOpeningBus"), "t_strict": (here, "StrictBus"),
             "t_nochannel": (here, "NoChannelBus"),
             "t_import_note": ("canplug_test_backend", "ImportNoteBus"),
             "t_missing": ("canplug_no_such_module", "Bus")}
    monkeypatch.setattr(can.interfaces, "BACKENDS", {**can.interfaces.BACKENDS, **names})
    valid = frozenset(can.interfaces.VALID_INTERFACES | set(names))
    monkeypatch.setattr(can.util, "VALID_INTERFACES", valid)
    monkeypatch.setattr(can.interface, "BACKENDS", can.interfaces.BACKENDS)
    yield
    sys.modules.pop("canplug_test_backend", None)


def _open(interface: str, **options: Any) -> can.BusABC:
    return open_python_can_bus(interface=interface, channel="ch0", bitrate=500_000, options=options)


def _warnings(caplog: pytest.LogCaptureFixture) -> list[str]:
    """The warnings that reached the root logger's handlers: under pytest, what
    python-can's lines would have printed on stderr outside it."""
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]


def _open_error(interface: str, **options: Any) -> str:
    with pytest.raises(TransportError) as info:
        _open(interface, **options)
    return str(info.value)


@pytest.mark.usefixtures("backends")
def test_what_python_can_logs_is_folded_into_the_one_error_line(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="can")
    message = _open_error("t_loud")
    assert message == ("cannot open CAN bus interface='t_loud' channel='ch0': no adapter found "
                       "(python-can: You won't be able to use this backend without its driver!)")
    # what is below a warning is not folded: it is logged as it would have been
    assert [r.getMessage() for r in caplog.records] == ["an info line: not folded, logged as usual"]


@pytest.mark.usefixtures("backends")
def test_any_exception_of_the_backend_is_a_transport_error(caplog: pytest.LogCaptureFixture) -> None:
    assert _open_error("t_buggy") == ("cannot open CAN bus interface='t_buggy' channel='ch0': "
                                      "KeyError: 'driver_handle'")
    assert _warnings(caplog) == []


@pytest.mark.usefixtures("backends")
def test_a_half_built_bus_does_not_print_its_shutdown_warning(caplog: pytest.LogCaptureFixture) -> None:
    assert _open_error("t_half") == "cannot open CAN bus interface='t_half' channel='ch0': driver missing"
    assert _warnings(caplog) == []


@pytest.mark.usefixtures("backends")
def test_what_the_backend_import_logged_is_folded_into_every_failure(
        caplog: pytest.LogCaptureFixture) -> None:
    # checking the configuration imports the backend first: it must not print either
    assert check_bus_arguments("t_import_note", "ch0", 500_000, {}) is None
    expected = ("cannot open CAN bus interface='t_import_note' channel='ch0': NameError: name "
                "'canGetNumberOfChannels' is not defined (python-can: Vendor canlib is unavailable.)")
    assert _open_error("t_import_note") == expected
    assert _open_error("t_import_note") == expected
    assert _warnings(caplog) == []


@pytest.mark.usefixtures("backends")
def test_another_threads_log_lines_are_not_taken(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, logger="can")
    message = _open_error("t_neighbour")
    assert "another thread" not in message
    assert [r.getMessage() for r in caplog.records] == ["from another thread"]
    assert logging.getLogger("can").propagate  # restored


@pytest.mark.usefixtures("backends")
def test_a_successful_open_logs_as_usual(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, logger="can")
    bus = _open("t_opens")
    bus.shutdown()
    assert [r.getMessage() for r in caplog.records] == ["timestamps are relative to boot time"]


def test_socketcand_without_host_and_port_is_a_transport_error() -> None:
    # python-can raises TypeError from the constructor
    message = _open_error("socketcand")
    assert message.startswith("cannot open CAN bus interface='socketcand' channel='ch0': TypeError: ")
    assert "'host' and 'port'" in message


@pytest.mark.parametrize("interface", ["kvaser", "cantact", "neousys", "slcan", "socketcand", "pcan",
                                       "seeedstudio", "iscan"])
def test_run_on_a_missing_adapter_prints_one_line(interface: str, tmp_path: Path) -> None:
    config = tmp_path / "hw.yaml"
    # what check can refuse it does (socketcand needs host and port): give it them,
    # so that this is the open failing, at run time
    options = ", options: {host: 127.0.0.1, port: 1}" if interface == "socketcand" else ""
    config.write_text(f"bus: {{interface: {interface}, channel: '0'{options}}}\n"
                      "devices:\n  - {name: m1, type: cubemars_ak80_9, node_id: 1}\n", encoding="utf-8")
    result = subprocess.run([sys.executable, "-m", "canplug", "run", str(config), "--duration", "0.1"],
                            cwd=tmp_path, capture_output=True, text=True, timeout=60)
    if result.returncode == 0:
        pytest.skip(f"this machine has a working {interface} adapter")
    assert result.returncode == 1, result.stderr
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith(f"error: cannot open CAN bus interface='{interface}' channel='0': ")


# ---- check_bus_arguments --------------------------------------------------------

def test_check_refuses_socketcand_without_host_and_port() -> None:
    problem = check_bus_arguments("socketcand", "can0", 500_000, {"tcp_tune": True})
    assert problem == BusArgumentProblem(
        "options", "interface 'socketcand' (python-can SocketCanDaemonBus) requires host and port: "
                   "expected them under options, found options: tcp_tune")
    assert str(problem).startswith("options: interface 'socketcand' ")
    assert check_bus_arguments("socketcand", "can0", 500_000, {"host": "10.0.0.2"}) == BusArgumentProblem(
        "options", "interface 'socketcand' (python-can SocketCanDaemonBus) requires port: "
                   "expected it under options, found options: host")
    assert check_bus_arguments("socketcand", "can0", 500_000, {"host": "10.0.0.2", "port": 29536}) is None


def test_check_accepts_what_a_backend_takes_as_keywords() -> None:
    assert check_bus_arguments("virtual", "x", 1_000_000, {"receive_own_messages": False,
                                                           "anything": 1}) is None
    assert check_bus_arguments("virtual", "x", 1_000_000, {}, fd=True, data_bitrate=5_000_000) is None


@pytest.mark.usefixtures("backends")
def test_check_names_an_argument_the_backend_does_not_take() -> None:
    ok = {"serial_number": "A1"}
    assert check_bus_arguments("t_strict", "ch0", 500_000, ok) is None
    assert check_bus_arguments("t_strict", "ch0", 500_000, {**ok, "config_context": "x"}) is None  # can.Bus's own
    assert check_bus_arguments("t_strict", "ch0", 500_000, {**ok, "sample_point": 0.8}) == BusArgumentProblem(
        "options.sample_point", "interface 't_strict' (python-can StrictBus) does not take "
                                "'sample_point'; expected one of: serial_number, bitrate, can_filters")
    assert check_bus_arguments("t_strict", "ch0", 500_000, ok, fd=True) == BusArgumentProblem(
        "fd", "interface 't_strict' (python-can StrictBus) does not take 'fd'; expected one of: "
              "serial_number, bitrate, can_filters")
    assert check_bus_arguments("t_strict", "ch0", 500_000, {}) == BusArgumentProblem(
        "options", "interface 't_strict' (python-can StrictBus) requires serial_number: expected it "
                   "under options, found options: none")
    assert check_bus_arguments("t_nochannel", "ch0", 500_000, {}) == BusArgumentProblem(
        "channel", "interface 't_nochannel' (python-can NoChannelBus) takes no channel, found 'ch0'")


@pytest.mark.usefixtures("backends")
def test_check_leaves_a_backend_it_cannot_import_to_run_time() -> None:
    assert check_bus_arguments("t_missing", "ch0", 500_000, {"whatever": 1}) is None


@pytest.mark.parametrize(("filters", "key", "message"), [
    ({"can_id": 1, "can_mask": 2}, "options.can_filters",
     "expected a list of filters {can_id: INT, can_mask: INT[, extended: BOOL]}, "
     "found dict {'can_id': 1, 'can_mask': 2}"),
    ([7], "options.can_filters[0]",
     "expected a mapping {can_id: INT, can_mask: INT[, extended: BOOL]}, found int 7"),
    ([{"can_id": 1, "can_mask": 0x7FF}, {"can_id": 0x10}], "options.can_filters[1].can_mask",
     "expected an integer 0..0x1FFFFFFF, found nothing"),
    ([{"can_id": True, "can_mask": 1}], "options.can_filters[0].can_id",
     "expected an integer 0..0x1FFFFFFF, found True"),
    ([{"can_id": "0x10", "can_mask": 1}], "options.can_filters[0].can_id",
     "expected an integer 0..0x1FFFFFFF, found '0x10'"),
    ([{"can_id": 1 << 29, "can_mask": 1}], "options.can_filters[0].can_id",
     "expected an integer 0..0x1FFFFFFF, found 536870912"),
    ([{"can_id": 1, "can_mask": 1, "extended": "yes"}], "options.can_filters[0].extended",
     "expected true or false, found 'yes'"),
    ([{"can_id": 1, "can_mask": 1, "mask": 1}], "options.can_filters[0].mask",
     "expected only can_id, can_mask and extended, found 'mask'"),
])
def test_check_refuses_can_filters_python_can_would_fail_on(filters: object, key: str,
                                                             message: str) -> None:
    assert check_bus_arguments("virtual", "x", 1_000_000, {"can_filters": filters}) == BusArgumentProblem(
        key, message)


def test_check_accepts_good_can_filters() -> None:
    filters = [{"can_id": 0x10, "can_mask": 0x7F0}, {"can_id": 0x1F, "can_mask": 0x1FFFFFFF, "extended": True}]
    assert check_bus_arguments("virtual", "x", 1_000_000, {"can_filters": filters}) is None
    assert check_bus_arguments("virtual", "x", 1_000_000, {"can_filters": None}) is None


def test_check_prints_nothing_for_a_backend_whose_import_logs(caplog: pytest.LogCaptureFixture) -> None:
    check_bus_arguments("kvaser", "0", 500_000, {})
    check_bus_arguments("slcan", "/dev/ttyACM0", 500_000, {})
    assert _warnings(caplog) == []


@pytest.mark.usefixtures("backends")
def test_a_record_below_warning_is_handled_once(caplog: pytest.LogCaptureFixture) -> None:
    # the handlers of the logger that logged it had it already; only those above "can" get it again
    seen: list[str] = []

    class Counting(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            seen.append(record.getMessage())

    counting = Counting()
    log.addHandler(counting)
    caplog.set_level(logging.INFO, logger="can")
    try:
        _open_error("t_loud")
    finally:
        log.removeHandler(counting)
    assert seen == ["You won't be able to use this backend without its driver!",
                    "an info line: not folded, logged as usual"]
    assert [r.getMessage() for r in caplog.records] == ["an info line: not folded, logged as usual"]
