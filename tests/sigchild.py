"""The child process of ``tests/test_signals.py``: runs ``canplug.cli.main``
while a second virtual bus on the same channel records every frame.

python-can's ``virtual`` bus is in-process only, so the recorder must live
in the process that runs the CLI. Usage::

    python sigchild.py CHANNEL RECORD NOTIFY_FD WAIT_FD PAUSE -- CLI ARGS...

Every frame seen on ``CHANNEL`` is appended to ``RECORD`` as ``ID DATA``
(hex), flushed per frame; the frames still queued when ``main`` returns are
written before the child exits with ``main``'s status.

``PAUSE`` makes the child stop at one point and wait for the parent: it writes
the point's name and a newline to ``NOTIFY_FD``, then blocks until it reads a
line from ``WAIT_FD`` (the parent sends its signal first, then that line):

- ``none``: no pause;
- ``plugins``: before the plugins load;
- ``config``: before the configuration is loaded and checked;
- ``enable``: just after the first enable frame (enter motor mode) is sent;
- ``exit``: just after the first exit frame (exit motor mode) is sent;
- ``cycle``: after the loop's first controller call, the child only says so
  (writes ``cycle``) and goes on without waiting;
- ``returned``: after ``main`` has returned (the command is over, the process
  about to exit).

``main`` runs as the console script runs it (``exiting=True``).
"""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Callable
from typing import Any, TypeVar

import can
import can.interfaces.virtual

ENTER = bytes.fromhex("FFFFFFFFFFFFFFFC")
EXIT = bytes.fromhex("FFFFFFFFFFFFFFFD")

F = TypeVar("F", bound=Callable[..., Any])


def main() -> int:
    channel, record_path, notify_fd, wait_fd, pause = sys.argv[1:6]
    assert sys.argv[6] == "--", sys.argv
    cli_args = sys.argv[7:]
    notify = os.fdopen(int(notify_fd), "w", buffering=1)
    wait = os.fdopen(int(wait_fd), "r")

    def hold(point: str) -> None:
        notify.write(point + "\n")
        notify.flush()
        wait.readline()

    listener = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    record = open(record_path, "w", encoding="ascii")
    done = threading.Event()
    lock = threading.Lock()

    def write(msg: can.Message) -> None:
        with lock:
            record.write(f"{msg.arbitration_id:x} {bytes(msg.data).hex().upper()}\n")
            record.flush()

    def recorder() -> None:
        while not done.is_set():
            msg = listener.recv(timeout=0.05)
            if msg is not None:
                write(msg)

    thread = threading.Thread(target=recorder, name="recorder", daemon=True)
    thread.start()

    def hook_first_send(payload: bytes, point: str) -> None:
        original = can.interfaces.virtual.VirtualBus.send
        held = [False]

        def send(self: can.BusABC, msg: can.Message, timeout: float | None = None) -> None:
            original(self, msg, timeout)
            if not held[0] and bytes(msg.data) == payload:
                held[0] = True
                hold(point)

        can.interfaces.virtual.VirtualBus.send = send  # type: ignore[method-assign]

    def announce_first_cycle() -> None:
        import canplug.demo_controller

        original = canplug.demo_controller.DemoController.__call__
        announced = [False]

        def call(self: canplug.demo_controller.DemoController, t: float, period: float) -> None:
            original(self, t, period)
            if not announced[0]:
                announced[0] = True
                notify.write("cycle\n")
                notify.flush()

        canplug.demo_controller.DemoController.__call__ = call  # type: ignore[method-assign]

    def hook_call(module: Any, name: str, point: str) -> None:
        original = getattr(module, name)

        def call(*args: Any, **kwargs: Any) -> Any:
            hold(point)
            return original(*args, **kwargs)

        setattr(module, name, call)

    import canplug.app
    import canplug.cli

    if pause == "plugins":
        hook_call(canplug.cli, "load_plugins", pause)
    elif pause == "config":
        hook_call(canplug.app, "load_system", pause)  # check_config's, for check and run
    elif pause == "enable":
        hook_first_send(ENTER, pause)
    elif pause == "exit":
        hook_first_send(EXIT, pause)
    elif pause == "cycle":
        announce_first_cycle()
    else:
        assert pause in ("none", "returned"), pause

    try:
        status = canplug.cli.main(cli_args, exiting=True)
        if pause == "returned":
            hold(pause)
    finally:
        done.set()
        thread.join()
        while (msg := listener.recv(timeout=0.0)) is not None:
            write(msg)
        listener.shutdown()
        record.close()
    return status


if __name__ == "__main__":
    sys.exit(main())
