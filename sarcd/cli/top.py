"""sarcdump --top: feeds the frames of a live bus or a log to the model and shows a snapshot
every --interval seconds. A log is replayed at its own pace times --replay-speed (0: as fast
as it reads); its snapshots are taken at the log's times, so they do not depend on the speed."""

from __future__ import annotations

import curses
import sys
import time
from collections.abc import Callable, Iterable
from typing import Any

import can

from sarcd.frames.native import Protocol
from sarcd.inspect.decode import Decoded, decode
from sarcd.inspect.top import TopModel
from sarcd.inspect.topview import Curses, JsonLines, PlainText, Renderer


def renderer(json_lines: bool) -> Renderer:
    if json_lines:
        return JsonLines(sys.stdout)
    if sys.stdout.isatty():
        try:
            return Curses()
        except curses.error:  # a terminal curses cannot drive (TERM unset, dumb)
            pass
    return PlainText(sys.stdout)


class Replay:
    """Frames and snapshots of a log on the log's own timeline, paced against the wall clock."""

    def __init__(self, model: TopModel, view: Renderer, interval: float, speed: float,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.model, self.view, self.interval, self.speed = model, view, interval, speed
        self.clock, self.sleep = clock, sleep
        self._origin: tuple[float, float] | None = None  # (log time, wall time) of frame 1
        self._next: float | None = None
        self._shown: float | None = None
        self._last: float | None = None

    def _wait_until(self, t_log: float) -> None:
        if self.speed > 0 and self._origin is not None:
            left = self._origin[1] + (t_log - self._origin[0]) / self.speed - self.clock()
            if left > 0:
                self.sleep(left)

    def _show(self, t: float) -> None:
        self.view.show(self.model.snapshot(t))
        self._shown = t

    def add(self, d: Decoded) -> None:
        t = d.msg.timestamp
        if self._origin is None:
            self._origin, self._next = (t, self.clock()), t + self.interval
        while self._next is not None and self._next <= t:
            self._wait_until(self._next)
            self._show(self._next)
            self._next += self.interval
        self._wait_until(t)
        self.model.add(d)
        self._last = t if self._last is None else max(self._last, t)

    def finish(self) -> None:
        """The snapshot at the log's last frame, unless that was the last one shown."""
        if self._last is not None and self._last != self._shown:
            self._show(self._last)


def run(frames: Iterable[can.Message | None], proto: Protocol, keep: Callable[[Decoded], bool],
        args: Any, replay: bool) -> None:
    """Until the frames end, --count frames, or q on the terminal; None (live) is an idle tick."""
    model = TopModel(args.bitrate, args.window, args.vanish)
    view = renderer(args.json)
    player = Replay(model, view, args.interval, args.replay_speed) if replay else None
    next_live = time.time() + args.interval
    n = 0
    try:
        for msg in frames:
            if view.quit_requested():
                break
            if msg is not None:
                d = decode(proto, msg)
                if keep(d):
                    n += 1
                    if player is not None:
                        player.add(d)
                    else:
                        model.add(d)
            if player is None and time.time() >= next_live:
                view.show(model.snapshot(time.time()))
                next_live = time.time() + args.interval
            if args.count and n >= args.count:
                break
        if player is not None:
            player.finish()
        else:
            view.show(model.snapshot(time.time()))
    finally:
        view.close()
