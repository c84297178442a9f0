"""A recording made into a rosbag2 bag (``canplug bag LOG CONFIG DIR``): the
same bag ``canplug run --bag`` writes (:mod:`canplug.rosbag`), from a log
of any format ``--record`` writes, through the replay.

Two passes over the log: every frame as it is, on its bus's
``from_can_bus`` / ``to_can_bus`` at its own time; then the replay
(:class:`~canplug.tools.replay.Replay`: the engine's receive path on the
log's clock) for the states: a joint state at each step that brought new
feedback, the dynamic joint state at the bridge's rate, and the
diagnostics every ``interval_s`` and at each health change, all on the
log's wall-clock time.
"""

from __future__ import annotations

import shutil
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from canplug.device_type import DeviceType
from canplug.errors import ConfigError
from canplug.rosbag import RosBag, StateSampler, bag_layout, require_rosbags, ros2_config
from canplug.tools.replay import Replay
from canplug.tools.wire_map import read_log

__all__ = ["BagOfLog", "bag_of_log"]


@dataclass
class BagOfLog:
    """What :func:`bag_of_log` wrote: messages per topic, the log's frames
    and span, the replay's steps."""

    path: Path
    counts: dict[str, int]
    frames: int
    steps: int
    span_s: float


def bag_of_log(log: str | Path, config: str | Path, device_types: Mapping[str, DeviceType],
               out: str | Path, *, storage: str = "mcap", rate_hz: float | None = None,
               interval_s: float = 0.25) -> BagOfLog:
    """Write the bag of ``log`` (replayed with ``config``) to ``out``, a new
    directory. :class:`ConfigError` (one line) for a log that cannot be
    read, a directory that exists, rosbags missing."""
    require_rosbags("canplug bag")
    if not interval_s > 0:
        raise ConfigError(f"--interval: expected seconds > 0, found {interval_s}")
    if not Path(log).is_file():
        raise ConfigError(f"{log}: expected a log file, found "
                          f"{'a directory' if Path(log).is_dir() else 'nothing'} at this path")
    with Replay(log, config, device_types, rate_hz=rate_hz) as replay:
        layout = bag_layout(replay.system, ros2_config(replay.spec))
        bag = RosBag(out, layout, storage=storage, what="canplug bag")
        done = False
        try:
            frames = 0
            source = read_log(log, replay.spec.bus_specs, replay.wire)
            try:
                for frame in source:
                    bag.frame(frame.bus, round(frame.time_s * 1e9), frame.msg, frame.sent)
                    frames += 1
            finally:
                source.close()
            sampler = StateSampler(replay.system, layout, bag.write)
            steps = 0
            offset: int | None = None
            next_refresh = 0
            interval_ns = round(interval_s * 1e9)
            for step in replay.steps():
                if offset is None:  # the replay's clock -> the log's wall clock
                    assert replay.first_s is not None
                    offset = round(replay.first_s * 1e9) - (step.t_ns - round(step.t_s * 1e9))
                sampler.cycle(step.t_ns, offset)
                if step.t_ns >= next_refresh:
                    next_refresh = step.t_ns + interval_ns
                    sampler.refresh(replay.system.snapshot(), step.t_ns, offset)
                steps += 1
            if offset is not None and steps:  # the state at the log's end
                sampler.refresh(replay.system.snapshot(), replay.clock.now_ns(), offset)
            done = True
        finally:
            bag.close()
            if not done:  # a log that could not be read to its end: no half bag left behind
                shutil.rmtree(out, ignore_errors=True)
        if bag.error is not None:
            raise ConfigError(f"canplug bag {out}: {bag.error}")
        span = (replay.last_s or 0.0) - (replay.first_s or 0.0)
        return BagOfLog(Path(out), dict(bag.counts), frames, steps, span)
