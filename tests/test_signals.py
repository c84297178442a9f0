"""Signals end ``canplug run`` safely: the exit frame of every device goes out,
then the command exits with 128 + the signal's number.

Each test runs the CLI in a child process (``tests/sigchild.py``) that records
every frame on the bus's virtual channel through a second bus, because
python-can's ``virtual`` bus is in-process only. The parent sends the signals.
Where a signal must land at a given moment (during activation, between two
exit frames, while plugins load), the child stops there and says so, and
carries on only once the parent has sent it: no sleeping to synchronise.
Timeouts are a safety net against a hang, never a measurement.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from conftest import EXAMPLES

CHILD = Path(__file__).resolve().parent / "sigchild.py"
ARM4 = EXAMPLES / "arm4.yaml"
NODES = (1, 2, 3, 4)
ENTER = "FFFFFFFFFFFFFFFC"
EXIT = "FFFFFFFFFFFFFFFD"
TIMEOUT_S = 60.0  # a safety net: the child never needs it

pytestmark = pytest.mark.skipif(not hasattr(signal, "SIGHUP"), reason="POSIX signals")


class Child:
    """A ``canplug`` command in a child process, its frames recorded."""

    def __init__(self, tmp_path: Path, channel: str, pause: str, *cli_args: str) -> None:
        self.record = tmp_path / "frames.txt"
        notify_r, notify_w = os.pipe()
        wait_r, wait_w = os.pipe()
        self._notify = os.fdopen(notify_r, "r")
        self._wait = os.fdopen(wait_w, "w", buffering=1)
        self.proc = subprocess.Popen(
            [sys.executable, str(CHILD), channel, str(self.record), str(notify_w), str(wait_r),
             pause, "--", *cli_args],
            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            pass_fds=(notify_w, wait_r),
        )
        os.close(notify_w)
        os.close(wait_r)
        self.stdout: list[str] = []
        self.stderr: list[str] = []
        self._first_line = threading.Event()
        self._readers = [threading.Thread(target=self._read, args=(self.proc.stdout, self.stdout)),
                         threading.Thread(target=self._read, args=(self.proc.stderr, self.stderr))]
        for reader in self._readers:
            reader.start()

    def _read(self, stream: object, into: list[str]) -> None:
        assert hasattr(stream, "readline")
        for line in iter(stream.readline, ""):
            into.append(line)
            if into is self.stdout:
                self._first_line.set()
        self._first_line.set()  # EOF: whoever waits for a line must not wait on

    def running(self) -> None:
        """Wait until the loop runs: the first status line is out."""
        assert self._first_line.wait(TIMEOUT_S), "no status line from canplug run"
        assert self.stdout, "".join(self.stderr)
        assert json.loads(self.stdout[0])["loop"]["cycles"] > 0

    def paused(self, point: str) -> None:
        """Wait until the child holds at ``point``."""
        ready, _, _ = select.select([self._notify], [], [], TIMEOUT_S)
        assert ready, f"the child did not reach {point!r}"
        assert self._notify.readline().strip() == point, "".join(self.stderr)

    def resume(self) -> None:
        """Let a paused child carry on."""
        self._wait.write("go\n")
        self._wait.flush()

    def kill(self, signum: int) -> None:
        """Send ``signum`` to the child."""
        self.proc.send_signal(signum)

    def finish(self) -> int:
        """Wait for the child to exit; return its status."""
        status = self.proc.wait(timeout=TIMEOUT_S)
        for reader in self._readers:
            reader.join(TIMEOUT_S)
        return status

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        for reader in self._readers:
            reader.join(TIMEOUT_S)
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream is not None:
                stream.close()
        self._notify.close()
        try:
            self._wait.close()
        except BrokenPipeError:
            pass

    def frames(self) -> list[tuple[int, str]]:
        """Every frame the second bus saw, in order: (id, payload hex)."""
        out = []
        for line in self.record.read_text(encoding="ascii").splitlines():
            wire_id, data = line.split(" ") if " " in line else (line, "")
            out.append((int(wire_id, 16), data))
        return out


@pytest.fixture
def child_factory(tmp_path: Path, channel: str) -> Iterator[type[Child]]:
    children: list[Child] = []
    config = tmp_path / "arm4.yaml"
    text = ARM4.read_text(encoding="utf-8")
    assert "channel: canplug-arm4" in text
    config.write_text(text.replace("channel: canplug-arm4", f"channel: {channel}"), encoding="utf-8")

    class Factory(Child):
        def __init__(self, pause: str, *cli_args: str) -> None:
            super().__init__(tmp_path, channel, pause, *cli_args)
            children.append(self)

    yield Factory
    for child in children:
        child.close()


RUN = ("run", "arm4.yaml", "--json", "--status-interval", "0.05")
EXPECTED_STATUS = {signal.SIGINT: 130, signal.SIGTERM: 143, signal.SIGHUP: 129}


def assert_clean_exit(child: Child, status: int, expected: int) -> None:
    stderr = "".join(child.stderr)
    assert status == expected, (status, stderr)
    assert "Traceback" not in stderr, stderr
    assert "error:" not in stderr, stderr


def assert_every_device_left_safe(frames: list[tuple[int, str]], *, commanded: bool = True) -> None:
    """Each node's exit frame was sent, and nothing to that node after it."""
    for node in NODES:
        to_node = [data for wire_id, data in frames if wire_id == node]
        assert EXIT in to_node, (node, to_node[-5:])
        assert to_node[-1] == EXIT, (node, to_node[-5:])
        assert to_node[0] == ENTER, (node, to_node[:5])
        commands = [data for data in to_node if data not in (ENTER, EXIT)]
        assert bool(commands) == commanded, (node, len(commands))


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT],
                         ids=["SIGTERM", "SIGHUP", "SIGINT"])
def test_a_signal_to_a_running_loop_sends_every_exit_frame(child_factory: type[Child],
                                                           signum: int) -> None:
    child = child_factory("none", *RUN)
    child.running()
    child.kill(signum)
    assert_clean_exit(child, child.finish(), EXPECTED_STATUS[signum])
    assert_every_device_left_safe(child.frames())
    # the final snapshot is printed as after --duration, and says the run ended
    final = json.loads(child.stdout[-1])
    assert final["loop"]["cycles"] > 0


def test_a_signal_ends_a_long_wait_for_the_next_cycle(child_factory: type[Child]) -> None:
    # one cycle every 100 s: after its first cycle the loop waits; SIGTERM must end the wait
    child = child_factory("cycle", "run", "arm4.yaml", "--json", "--rate", "0.01")
    child.paused("cycle")
    child.kill(signal.SIGTERM)
    assert_clean_exit(child, child.finish(), 143)
    assert_every_device_left_safe(child.frames())
    assert json.loads(child.stdout[-1])["loop"]["cycles"] == 1


@pytest.mark.parametrize(("first", "second"),
                         [(signal.SIGINT, signal.SIGINT), (signal.SIGTERM, signal.SIGINT),
                          (signal.SIGINT, signal.SIGHUP)],
                         ids=["SIGINT-SIGINT", "SIGTERM-SIGINT", "SIGINT-SIGHUP"])
def test_a_second_signal_during_shutdown_does_not_cut_the_exit_frames_short(
        child_factory: type[Child], first: int, second: int) -> None:
    # the child holds just after the first exit frame: the second signal lands
    # in the middle of the deactivation, with three exit frames still to go
    child = child_factory("exit", *RUN)
    child.running()
    child.kill(first)
    child.paused("exit")
    child.kill(second)
    child.resume()
    assert_clean_exit(child, child.finish(), EXPECTED_STATUS[first])
    assert_every_device_left_safe(child.frames())


def test_a_signal_during_activation_deactivates_without_running_the_loop(
        child_factory: type[Child]) -> None:
    # the child holds after the first enable frame: three devices are not enabled yet
    child = child_factory("enable", *RUN)
    child.paused("enable")
    child.kill(signal.SIGTERM)
    child.resume()
    assert_clean_exit(child, child.finish(), 143)
    assert_every_device_left_safe(child.frames(), commanded=False)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP],
                         ids=["SIGINT", "SIGTERM", "SIGHUP"])
@pytest.mark.parametrize(("pause", "command"),
                         [("plugins", RUN), ("config", RUN), ("config", ("check", "arm4.yaml"))],
                         ids=["run-plugins", "run-config", "check-config"])
def test_a_signal_before_the_bus_opens_exits_quietly(child_factory: type[Child], pause: str,
                                                     command: tuple[str, ...], signum: int) -> None:
    child = child_factory(pause, *command)
    child.paused(pause)
    child.kill(signum)
    child.resume()
    status = child.finish()
    assert_clean_exit(child, status, EXPECTED_STATUS[signum])
    assert len(child.stderr) <= 1, child.stderr
    assert child.stdout == []
    assert child.frames() == []  # nothing was enabled, nothing sent


SECOND = {signal.SIGINT: signal.SIGTERM, signal.SIGTERM: signal.SIGHUP, signal.SIGHUP: signal.SIGINT}


@pytest.mark.parametrize("first", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP],
                         ids=["SIGINT", "SIGTERM", "SIGHUP"])
def test_a_signal_after_the_command_ended_does_not_change_its_status(
        child_factory: type[Child], first: int) -> None:
    # the child holds once main() has returned, as the process is about to exit:
    # a signal then must neither kill it (-15, -2, -1) nor change the status
    child = child_factory("returned", *RUN)
    child.running()
    child.kill(first)
    child.paused("returned")
    child.kill(SECOND[first])
    child.resume()
    assert_clean_exit(child, child.finish(), EXPECTED_STATUS[first])
    assert_every_device_left_safe(child.frames())


@pytest.mark.parametrize("burst", [(signal.SIGINT, signal.SIGTERM, signal.SIGHUP),
                                   (signal.SIGTERM, signal.SIGINT, signal.SIGINT, signal.SIGHUP),
                                   (signal.SIGHUP, signal.SIGTERM, signal.SIGINT)],
                         ids=["INT+TERM-HUP", "TERM+INT-INT-HUP", "HUP+TERM-INT"])
def test_signals_after_the_first_one_never_change_the_status(child_factory: type[Child],
                                                             burst: tuple[int, ...]) -> None:
    # the first signal stops the loop; the rest come in a burst while the first
    # exit frame is out, three still to go
    child = child_factory("exit", *RUN)
    child.running()
    child.kill(burst[0])
    child.paused("exit")
    for signum in burst[1:]:
        child.kill(signum)
    child.resume()
    assert_clean_exit(child, child.finish(), EXPECTED_STATUS[burst[0]])
    assert_every_device_left_safe(child.frames())


BURSTS = [(signal.SIGINT, signal.SIGTERM), (signal.SIGTERM, signal.SIGINT, signal.SIGHUP),
          (signal.SIGHUP, signal.SIGHUP, signal.SIGTERM, signal.SIGINT)]


@pytest.mark.parametrize("burst", BURSTS, ids=["INT-TERM", "TERM-INT-HUP", "HUP-HUP-TERM-INT"])
def test_a_burst_of_signals_ends_with_a_signal_status_and_every_exit_frame(
        child_factory: type[Child], burst: tuple[int, ...]) -> None:
    # no synchronisation on purpose: the signals land wherever they land (in the
    # loop, the shutdown, after main() returned); sent within microseconds, they
    # may all be pending before canplug handles the first, and then the kernel
    # and the interpreter decide which is received first (docs/reliability.md)
    child = child_factory("none", *RUN)
    child.running()
    for signum in burst:
        child.kill(signum)
    status = child.finish()
    assert status in {EXPECTED_STATUS[s] for s in burst}, (status, "".join(child.stderr))
    assert_clean_exit(child, status, status)
    assert_every_device_left_safe(child.frames())


@pytest.mark.parametrize("burst", BURSTS[:2], ids=["INT-TERM", "TERM-INT-HUP"])
def test_the_console_script_ends_a_burst_with_a_signal_status(tmp_path: Path, channel: str,
                                                              burst: tuple[int, ...]) -> None:
    config = tmp_path / "arm4.yaml"
    config.write_text(ARM4.read_text(encoding="utf-8").replace("channel: canplug-arm4",
                                                               f"channel: {channel}"),
                      encoding="utf-8")
    proc = subprocess.Popen([sys.executable, "-m", "canplug", *RUN], cwd=tmp_path, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()  # the loop runs
        assert json.loads(first)["loop"]["cycles"] > 0
        for signum in burst:
            proc.send_signal(signum)
        out, err = proc.communicate(timeout=TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode in {EXPECTED_STATUS[s] for s in burst}, (proc.returncode, err)
    assert "Traceback" not in err, err


def test_signals_are_received_in_the_order_they_arrived() -> None:
    """Python runs the handlers of signals pending together in the order of
    their numbers (SIGINT's before SIGTERM's); the wakeup pipe keeps the order
    they arrived in."""
    import ctypes

    from canplug.cli.signals import Signals

    kill = ctypes.CDLL(None, use_errno=True).kill  # libc's: os.kill runs the handlers at once
    stopped: list[bool] = []
    with Signals() as signals:
        signals.defer(lambda: stopped.append(True))
        pid = os.getpid()
        # all sent from inside one C call: no Python handler runs in between
        list(map(kill, [pid, pid, pid], [signal.SIGTERM, signal.SIGINT, signal.SIGTERM]))
    assert signals.received[:2] == [signal.SIGTERM, signal.SIGINT]
    assert signals.status == 143
    assert stopped == [True]  # the first one acted, once
