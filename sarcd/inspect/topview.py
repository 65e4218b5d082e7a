"""Drawing a --top snapshot: one text table (one row per node, the bus on the last line), shown
full-screen with curses on a terminal, printed periodically as plain text otherwise (so it can
be logged and tested), or as one JSON line per snapshot."""

from __future__ import annotations

import curses
import json
import time
from typing import Any, Protocol, TextIO

COLUMNS = (  # (heading, width; negative: left-aligned text)
    ("node", 4), ("ctrl", -12), ("fault", -18), ("drive", -8), ("dfault", -14), ("loop Hz", 7),
    ("cmd Hz", 7), ("fb Hz", 7), ("fb jit us", 9), ("ovr", 5), ("miss", 5), ("rms e rad", 9),
    ("I rms", 6), ("I pk", 6), ("J_hat", 6), ("Bk_hat", 7), ("tau_st_hat", 10), ("rho_hat", 7),
    ("age s", 6), ("", 0))


def _f(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def _fault(v: str | None) -> str:
    return "-" if v in (None, "None") else v


def _mark(n: dict[str, Any]) -> str:
    if n["vanished"]:
        return "VANISHED"
    if len(n["stale"]) > 2:  # a stopped controller: the JSON lists them
        return f"stale: {len(n['stale'])} messages"
    return "stale: " + ",".join(n["stale"]) if n["stale"] else ""


def _row(n: dict[str, Any]) -> list[str]:
    c, lp, d, m = n["controller"], n["loop"], n["drive"], n["messages"]
    rate = lambda name: _f(m.get(name, {}).get("rate_hz"), ".1f")  # noqa: E731
    return [str(n["node"]), c["state"] or "-", _fault(c["fault"]), d["state"] or "-",
            _fault(d["fault"]), _f(lp["rate_hz"], ".1f"), rate("CurrentCommand"),
            rate("DriveFeedback"), _f(m.get("DriveFeedback", {}).get("jitter_us_p99"), ".0f"),
            _f(c["overruns"], "d"), _f(lp["missed_feedback"], "d"), _f(lp["rms_error"], ".2e"),
            _f(lp["current_rms"], ".2f"), _f(lp["current_peak"], ".2f"), _f(c["J_hat"], ".3f"),
            _f(lp["Bk_hat"], ".2f"), _f(c["tau_st_hat"], ".3f"), _f(lp["rho_hat"], ".3f"),
            _f(n["age_s"], ".2f"), _mark(n)]


def _line(cells: list[str]) -> str:
    return " ".join(c.rjust(w) if w > 0 else c.ljust(-w) for c, (_, w) in
                    zip(cells, COLUMNS, strict=True)).rstrip()


def bus_line(snap: dict[str, Any]) -> str:
    b = snap["bus"]
    sync = b["messages"].get("Sync", {})
    bad = sum(b["bad_frames"].values())
    return (f"bus load {_f(b['bus_load_pct'], '.1f')}% of {b['bitrate']} bit/s, "
            f"{_f(b['frames_per_s'], '.0f')} frames/s, Sync {_f(sync.get('rate_hz'), '.1f')} Hz "
            f"(jitter p99 {_f(sync.get('jitter_us_p99'), '.0f')} us), {b['frames']} frames, "
            f"{bad} bad, over the last {snap['window_s']:g} s")


def format_table(snap: dict[str, Any]) -> str:
    """The snapshot as text: a heading, one row per node, the bus line."""
    lines = [_line([h for h, _ in COLUMNS])]
    lines += [_line(_row(n)) for n in snap["nodes"].values()]
    lines.append(bus_line(snap))
    return "\n".join(lines)


class Renderer(Protocol):
    def show(self, snap: dict[str, Any]) -> None: ...

    def close(self) -> None: ...

    def quit_requested(self) -> bool: ...


class JsonLines:
    def __init__(self, out: TextIO) -> None:
        self.out = out

    def show(self, snap: dict[str, Any]) -> None:
        self.out.write(json.dumps(snap) + "\n")
        self.out.flush()

    def close(self) -> None:
        return None

    def quit_requested(self) -> bool:
        return False


class PlainText(JsonLines):
    """Each snapshot as a table under a line with its time, for a log or a pipe."""

    def show(self, snap: dict[str, Any]) -> None:
        stamp = time.strftime("%H:%M:%S", time.gmtime(snap["t"]))
        ms = int(snap["t"] * 1000) % 1000
        self.out.write(f"--- {stamp}.{ms:03d} UTC\n{format_table(snap)}\n\n")
        self.out.flush()


class Curses:
    """Full screen, redrawn on each snapshot; q quits."""

    def __init__(self) -> None:
        self.screen = curses.initscr()
        curses.noecho()
        curses.cbreak()
        self.screen.nodelay(True)
        self._quit = False

    def show(self, snap: dict[str, Any]) -> None:
        self.screen.erase()
        rows, cols = self.screen.getmaxyx()
        text = format_table(snap).splitlines()
        head = "sarcdump --top   " + time.strftime("%H:%M:%S", time.gmtime(snap["t"])) + \
            " UTC   q quits"
        for y, line in enumerate([head, "", *text[:-1]][:rows - 2]):
            self.screen.addnstr(y, 0, line, cols - 1, curses.A_BOLD if y in (0, 2) else 0)
        self.screen.addnstr(rows - 1, 0, text[-1], cols - 1, curses.A_REVERSE)
        self.screen.refresh()

    def quit_requested(self) -> bool:
        self._quit = self._quit or self.screen.getch() in (ord("q"), ord("Q"))
        return self._quit

    def close(self) -> None:
        curses.nocbreak()
        curses.echo()
        curses.endwin()
