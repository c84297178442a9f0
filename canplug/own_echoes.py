"""Own-frame echoes of transports that loop a sender's frames back to it.

python-can's ``udp_multicast`` bus joins a multicast group with loopback on
(that is how processes on one machine hear each other), so every frame a
process sends comes back to its own socket; the backend does not drop them
(it cannot tell them apart: every member sends from the same port). Counted
as received, a host's own commands would be unknown traffic, and a
simulator would take its own replies for the host's frames.

:class:`DropOwnEchoes` wraps such a bus: it remembers what it sent and drops
the first received frame equal to one of them (id, format, payload), in
order. The echo of a frame is queued on the socket while ``sendto`` runs,
so it comes before anything received after the send; a frame another node
sent, identical to one of ours and arriving between our send and its echo,
would be taken for the echo (the echo then counts as that frame).
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Any

import can

__all__ = ["DropOwnEchoes", "ECHOING_INTERFACES", "frame_signature"]

ECHOING_INTERFACES = frozenset({"udp_multicast"})
"""python-can interfaces that deliver a bus's own frames back to it."""

_MEMORY = 4096  # frames sent whose echo may still come


def frame_signature(msg: can.Message) -> tuple[Any, ...]:
    """What identifies a frame on the wire: id, format and payload."""
    return (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_fd,
            msg.dlc if msg.is_remote_frame else bytes(msg.data))


class DropOwnEchoes(can.BusABC):
    """A python-can bus that drops the echoes of its own frames (see the module
    docstring); ``echoes_dropped`` counts them. It owns ``inner``."""

    def __init__(self, inner: can.BusABC) -> None:
        self._inner = inner
        self._sent: deque[tuple[Any, ...]] = deque(maxlen=_MEMORY)
        self._lock = threading.Lock()
        self.echoes_dropped = 0
        self.channel_info = f"{inner.channel_info} (own echoes dropped)"
        super().__init__(channel=getattr(inner, "channel", "") or "", can_filters=inner.filters)
        self._can_protocol = inner.protocol

    @property
    def inner(self) -> can.BusABC:
        """The wrapped bus."""
        return self._inner

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send on the inner bus and expect the echo."""
        signature = frame_signature(msg)
        with self._lock:  # before the send: the echo may be read while it returns
            self._sent.append(signature)
        try:
            self._inner.send(msg, timeout)
        except BaseException:
            with self._lock:
                for index in range(len(self._sent) - 1, -1, -1):
                    if self._sent[index] == signature:
                        del self._sent[index]
                        break
            raise

    def _is_echo(self, msg: can.Message) -> bool:
        with self._lock:
            if not self._sent:
                return False
            signature = frame_signature(msg)
            for index, sent in enumerate(self._sent):
                if sent == signature:
                    for _ in range(index + 1):  # older ones' echoes were lost
                        self._sent.popleft()
                    self.echoes_dropped += 1
                    return True
        return False

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        while True:
            if self._inner_reads_recv:  # a backend with its own recv()
                msg = self._inner.recv(timeout=timeout)
            else:
                msg, _ = self._inner._recv_internal(timeout=timeout)
            if msg is None or not self._is_echo(msg):
                return msg, False
            timeout = 0.0  # an echo taken: look once more, without waiting

    @property
    def _inner_reads_recv(self) -> bool:
        return getattr(type(self._inner), "recv", None) is not can.BusABC.recv

    @property
    def state(self) -> can.BusState:
        """The inner bus's state."""
        state: can.BusState = self._inner.state
        return state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        self._inner.state = new_state

    def fileno(self) -> int:
        """The inner bus's file descriptor."""
        fileno: int = self._inner.fileno()
        return fileno

    def shutdown(self) -> None:
        """Shut the inner bus down."""
        super().shutdown()
        self._inner.shutdown()
