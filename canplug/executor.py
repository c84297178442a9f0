"""Write plans and the executor that sends them.

``write()`` builds a :class:`WritePlan` (what to send, how far apart, how long
each send may take, by when); :class:`FrameExecutor` carries it out. Frame
``i`` of a plan is due at ``start + i * inter_frame_delay``: waits aim at
absolute deadlines, so small lateness never accumulates over a burst.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import can

from canplug.bus import CanBus
from canplug.clock import Clock

__all__ = ["WritePlan", "ExecuteResult", "FrameExecutor"]


@dataclass(frozen=True, slots=True)
class WritePlan:
    """What one ``write()`` sends.

    ``inter_frame_delay_ns`` spaces the frames; ``frame_timeout_ns`` bounds each
    send; frames not started by ``deadline_ns`` (if given) are skipped.
    """

    frames: tuple[can.Message, ...]
    inter_frame_delay_ns: int = 0
    frame_timeout_ns: int = 1_000_000
    deadline_ns: int | None = None

    def offsets_ns(self) -> list[int]:
        """Planned send time of each frame relative to the plan's start."""
        return [i * self.inter_frame_delay_ns for i in range(len(self.frames))]

    @classmethod
    def of(cls, frames: Sequence[can.Message], *, inter_frame_delay_ns: int = 0,
           frame_timeout_ns: int = 1_000_000, deadline_ns: int | None = None) -> WritePlan:
        """Build a plan from any sequence of frames."""
        return cls(tuple(frames), inter_frame_delay_ns, frame_timeout_ns, deadline_ns)


@dataclass(frozen=True, slots=True)
class ExecuteResult:
    """Outcome of one plan: frames sent, failed (send refused), skipped (past
    the deadline)."""

    sent: int
    failed: int
    skipped: int

    @property
    def ok(self) -> bool:
        """True when every frame of the plan was accepted by the host TX path."""
        return self.failed == 0 and self.skipped == 0


class FrameExecutor:
    """Sends write plans on one bus with deadline-based pacing."""

    def __init__(self, bus: CanBus, clock: Clock) -> None:
        self.bus = bus
        self._clock = clock
        self.plans = 0
        self.frames_failed = 0
        self.frames_skipped = 0

    def execute(self, plan: WritePlan) -> ExecuteResult:
        """Send ``plan``'s frames in order, frame ``i`` no earlier than
        ``start + i * inter_frame_delay``."""
        clock = self._clock
        send = self.bus.send
        timeout_s = plan.frame_timeout_ns / 1e9
        delay = plan.inter_frame_delay_ns
        deadline = plan.deadline_ns
        start = clock.now_ns()
        sent = failed = 0
        frames = plan.frames
        for index, frame in enumerate(frames):
            if index and delay:
                clock.sleep_until(start + index * delay)
            if deadline is not None and clock.now_ns() > deadline:
                skipped = len(frames) - index
                self._account(failed, skipped)
                return ExecuteResult(sent, failed, skipped)
            if send(frame, timeout_s):
                sent += 1
            else:
                failed += 1
        self._account(failed, 0)
        return ExecuteResult(sent, failed, 0)

    def _account(self, failed: int, skipped: int) -> None:
        self.plans += 1
        self.frames_failed += failed
        self.frames_skipped += skipped
