"""Freshness of a device's feedback: the ``ok -> stale -> lost -> ok`` state machine.

- **stale** when the newest feedback is older than ``stale_timeout``, or when
  ``max_missed`` consecutive expected replies did not come (command-response:
  a command went out and its reply never came), or when ``max_late``
  consecutive replies came late (after the next frame owing one had gone
  out: the feedback they carry is a cycle old);
- **lost** when the newest feedback is older than ``lost_timeout`` (or none
  ever came);
- back to **ok** only after ``recover_after`` consecutive good frames while
  fresh (hysteresis: one lucky frame does not make a flaky device healthy).

Time is passed in (nanoseconds), so the machine is tested without sleeping.

Each transition is a record of the ``canplug.health`` logger, naming the
stream: to ``stale`` or ``lost`` a WARNING (with why: the age against the
timeout, or the replies missed in a row), back to ``ok`` an INFO (how long
it was not), the first ``ok`` a DEBUG; a stream that has received nothing
for its lost timeout since it was first judged, one WARNING. Nothing is
logged while the state holds: the cost per cycle stays one comparison.

A stream that is only owed answers now and then (``owed_only``: the reply
to an action, never to the control loop's commands) is judged by those
answers alone: ``ok`` from the start and while quiet, ``stale`` after
``max_missed`` answers in a row did not come, never ``lost``.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from enum import Enum

__all__ = ["Health", "FreshnessCounters", "Freshness"]

_log = logging.getLogger("canplug.health")  # named for what it logs: a device's health


class Health(str, Enum):
    """Freshness of a device's feedback: ``ok`` (recent), ``stale`` (too old,
    or replies missing), ``lost`` (older than the lost timeout, or never seen)."""

    OK = "ok"
    STALE = "stale"
    LOST = "lost"


@dataclass(slots=True)
class FreshnessCounters:
    """Events of one freshness state machine."""

    missed: int = 0
    late: int = 0
    stale_events: int = 0
    lost_events: int = 0
    recoveries: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counters as a plain dict (for snapshots)."""
        return asdict(self)


class Freshness:
    """The freshness state machine of one feedback stream. ``name`` names it
    in the log (``device m1, stream reply``)."""

    def __init__(self, *, stale_timeout_ns: int, lost_timeout_ns: int, max_missed: int | None,
                 recover_after: int, name: str = "a feedback stream",
                 owed_only: bool = False, max_late: int | None = None) -> None:
        if recover_after < 1:
            raise ValueError(f"Freshness: expected recover_after >= 1, got {recover_after}")
        if max_late is not None and max_late < 1:
            raise ValueError(f"Freshness: expected max_late >= 1 or None, got {max_late}")
        self.stale_timeout_ns = stale_timeout_ns
        self.lost_timeout_ns = lost_timeout_ns
        self.max_missed = max_missed
        self.max_late = max_late
        self.recover_after = recover_after
        self.name = name
        self.owed_only = owed_only
        """A stream judged only by what it was owed (an action's answer): ok
        while nothing is missing, never stale or lost for being quiet."""
        self.state = Health.OK if owed_only else Health.LOST
        self.stamp_ns: int | None = None
        self.consecutive_missed = 0
        self.consecutive_late = 0
        self.counters = FreshnessCounters()
        self._good_run = 0
        self._missed_peak = 0
        self._late_peak = 0
        self._ever_ok = owed_only
        self._left_ok_ns: int | None = None  # when it last stopped being ok
        self._silent_since_ns: int | None = None  # first judged with nothing received
        self._silence_logged = False
        self._quiet_until_ns = 0
        """Before this time an ``ok`` state cannot change unless a miss comes:
        :meth:`evaluate` returns at once (its cost is per cycle, per stream)."""

    def age_ns(self, now_ns: int) -> int | None:
        """Time since the newest good frame, or ``None`` if none came yet."""
        return None if self.stamp_ns is None else now_ns - self.stamp_ns

    def on_good_frame(self, now_ns: int) -> None:
        """A valid frame arrived at ``now_ns``."""
        self.stamp_ns = now_ns
        self.consecutive_missed = 0
        self._good_run += 1

    def on_missed(self) -> None:
        """An expected reply did not come."""
        self._quiet_until_ns = 0
        self.counters.missed += 1
        self.consecutive_missed += 1
        # kept until evaluate(): the next reply may arrive before it is judged
        self._missed_peak = max(self._missed_peak, self.consecutive_missed)
        self._good_run = 0

    def on_late(self) -> None:
        """A reply came, but after the next frame owing one had gone out (it
        answers an older command: its feedback is stale for this cycle); its
        :meth:`on_good_frame` follows. With ``max_late``, a run of that many
        makes the stream stale, and each late reply from then on restarts the
        good run a recovery needs (it does not count in it)."""
        self.counters.late += 1
        late = self.consecutive_late = self.consecutive_late + 1
        if late > self._late_peak:
            self._late_peak = late
        if self.max_late is not None:
            self._quiet_until_ns = 0
            if late >= self.max_late:
                self._good_run = -1  # the reply's own on_good_frame follows: it does not count

    def on_time(self) -> None:
        """A reply came before the next frame owing one went out: a run of late
        replies ends."""
        self.consecutive_late = 0

    def evaluate(self, now_ns: int) -> Health:
        """Advance the state machine to ``now_ns`` and return the state."""
        if now_ns < self._quiet_until_ns:
            return Health.OK
        age = self.age_ns(now_ns)
        # the longest run of misses since the last judgement, even if a reply ended it since
        missed = max(self._missed_peak, self.consecutive_missed)
        self._missed_peak = 0
        late = max(self._late_peak, self.consecutive_late)
        self._late_peak = 0
        too_late = self.max_late is not None and late >= self.max_late
        if age is None or age > self.stale_timeout_ns:
            self._good_run = 0  # a run of good frames must be a fresh one
        if self.owed_only:
            if too_late or (self.max_missed is not None and missed >= self.max_missed):
                target = Health.STALE
            else:
                target = Health.OK
        elif age is None or age > self.lost_timeout_ns:
            target = Health.LOST
            if age is None and not self._silence_logged:
                self._note_silence(now_ns)
        elif age > self.stale_timeout_ns or too_late or (
            self.max_missed is not None and missed >= self.max_missed
        ):
            target = Health.STALE
        else:
            target = Health.OK
        state = self.state
        if target is Health.OK:
            if state is Health.OK:
                if not missed and not too_late and self.stamp_ns is not None:
                    self._quiet_until_ns = self.stamp_ns + self.stale_timeout_ns
                return state
            if self._good_run < self.recover_after:
                return state  # hysteresis: not yet enough good frames
            if self._ever_ok:
                self.counters.recoveries += 1
                since = self._left_ok_ns if self._left_ok_ns is not None else now_ns
                _log.info("%s: ok again (was %s; not ok for %s ms; %d good frames)", self.name,
                          state.value, _ms(now_ns - since), self._good_run)
            else:
                _log.debug("%s: ok (first frames)", self.name)
            self._ever_ok = True
            self.state = Health.OK
        elif target is Health.LOST:
            if state is not Health.LOST:
                self.counters.lost_events += 1
                self.state = Health.LOST
                if state is Health.OK:
                    self._left_ok_ns = now_ns
                _log.warning("%s: lost: %s", self.name,
                             "nothing received" if age is None else
                             f"no frame for {_ms(age)} ms (lost timeout {_ms(self.lost_timeout_ns)} ms)")
        elif state is Health.OK or (state is Health.LOST and too_late):
            # target stale; a lost device stays lost until it recovers, unless its
            # replies come, fresh, but late: it is heard, its feedback is old
            self.counters.stale_events += 1
            self.state = Health.STALE
            if state is Health.OK:
                self._left_ok_ns = now_ns
            if age is not None and age > self.stale_timeout_ns:
                why = f"no frame for {_ms(age)} ms (stale timeout {_ms(self.stale_timeout_ns)} ms)"
            elif self.max_missed is not None and missed >= self.max_missed:
                why = f"{missed} replies missed in a row (max_missed {self.max_missed})"
            else:
                why = (f"{late} replies late in a row, each after the next command (max_late "
                       f"{self.max_late}): the feedback is a cycle old")
            _log.warning("%s: stale: %s", self.name, why)
        return self.state

    def _note_silence(self, now_ns: int) -> None:
        """Nothing ever received: one warning once the lost timeout has passed
        since the stream was first judged (it starts lost: no transition says it)."""
        if self._silent_since_ns is None:
            self._silent_since_ns = now_ns
        elif now_ns - self._silent_since_ns > self.lost_timeout_ns:
            self._silence_logged = True
            _log.warning("%s: lost: nothing received in %s ms", self.name,
                         _ms(now_ns - self._silent_since_ns))


def _ms(ns: int) -> str:
    ms = ns / 1e6
    return f"{ms:.1f}" if abs(ms) < 1000 else f"{ms:.0f}"
