"""Does a recording play back what it holds? Counts for the run summary (issue 11, item 5).

Two views of one file:
- the file: a `.db3` is a rosbag2 SQLite database; `PRAGMA quick_check` says whether its pages are
  intact, and the color image messages in it are the frames it holds (`.bag` files: not read here);
- the playback: each frameset's color and depth frame numbers and timestamps, per stream. A number
  that skips ahead is a gap (frames the camera or the recorder lost), one that is not after the
  previous (or a timestamp that goes back) is out of order (a duplicate or a reordered frame).

At the end of the file, the frames the file holds that never played are counted too. librealsense's
syncer may drop the first frame pairs when playback starts (up to 2 seen with intact files, see
`SYNC_START_LOSS`); that many unplayed frames alone do not make a recording damaged.
"""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass, field
from pathlib import Path

SYNC_START_LOSS = 2


def db3_contents(path: Path) -> tuple[int | None, str]:
    """(color frames the .db3 holds or None, what is wrong with the file or "")."""
    try:
        con = sqlite3.connect(f"file:{Path(path).resolve()}?mode=ro&immutable=1", uri=True)
    except sqlite3.Error as err:
        return None, f"not readable as a .db3 ({err})"
    try:
        check = [row[0] for row in con.execute("PRAGMA quick_check")]
        problem = "" if check == ["ok"] else f"file check failed ({check[0].splitlines()[-1][:120]})"
        n = con.execute("SELECT COUNT(*) FROM messages m JOIN topics t ON m.topic_id = t.id "
                        "WHERE t.name LIKE '%/Color_%/image/data%'").fetchone()[0]
        return int(n), problem
    except sqlite3.Error as err:
        return None, f"file check failed ({err})"
    finally:
        con.close()


@dataclass
class _Stream:
    numbers: set = field(default_factory=set)
    last_number: int | None = None
    last_ts: float | None = None

    def see(self, number: int, ts_ms: float) -> bool:
        """Whether this frame is out of order (its number or timestamp not after the previous one)."""
        disorder = self.last_number is not None and (number <= self.last_number or ts_ms < self.last_ts)
        self.numbers.add(number)
        self.last_number, self.last_ts = number, ts_ms
        return disorder

    @property
    def gaps(self) -> int:
        """Numbers between the first and the last that never played (a late frame fills its gap)."""
        return max(self.numbers) - min(self.numbers) + 1 - len(self.numbers) if self.numbers else 0


@dataclass
class RecordingIntegrity:
    in_file: int | None = None  # color frames the file holds (.db3), None where unknown
    file_problem: str = ""
    played: int = 0
    out_of_order: int = 0  # framesets whose color or depth number / timestamp is not after the previous
    read_failures: int = 0  # playback failed mid-file (the rest of the file is not played)
    ended: bool = False  # played to the end of the file
    _streams: dict = field(default_factory=lambda: {"color": _Stream(), "depth": _Stream()}, repr=False)

    @classmethod
    def for_file(cls, path: Path) -> RecordingIntegrity:
        if Path(path).suffix.lower() == ".db3":
            n, problem = db3_contents(path)
            return cls(in_file=n, file_problem=problem)
        return cls()

    def see(self, color: tuple[int, float], depth: tuple[int, float]) -> None:
        """One played frameset: (frame number, timestamp in ms) of its color and depth frames."""
        self.played += 1
        bad_c = self._streams["color"].see(*color)
        bad_d = self._streams["depth"].see(*depth)
        self.out_of_order += bad_c or bad_d

    @property
    def gaps(self) -> int:
        """Frames missing by frame number between the first and the last played (either stream)."""
        return max(s.gaps for s in self._streams.values())

    @property
    def unplayed(self) -> int:
        """Frames the file holds that never played (known only at its end, for a .db3)."""
        if not self.ended or self.in_file is None:
            return 0
        return max(0, self.in_file - self.played)

    @property
    def damaged(self) -> bool:
        return bool(self.played == 0 or self.gaps or self.out_of_order or self.read_failures or self.file_problem
                    or self.unplayed > SYNC_START_LOSS)

    def problems(self) -> dict[str, int]:
        """The counts that make it damaged, for the summary's `errors`."""
        out = {"recording_gaps": self.gaps, "recording_out_of_order": self.out_of_order,
               "recording_read_failures": self.read_failures,
               "recording_unplayed": self.unplayed if self.unplayed > SYNC_START_LOSS else 0,
               "recording_file_check": int(bool(self.file_problem)),
               "recording_nothing_played": int(self.played == 0)}
        return {k: v for k, v in out.items() if v}

    def line(self) -> str:
        held = f" of {self.in_file} in the file" if self.in_file is not None else ""
        parts = [f"{self.played} frames played{held}"]
        if self.gaps:
            parts.append(f"{self.gaps} missing by frame number")
        if self.out_of_order:
            parts.append(f"{self.out_of_order} out of order")
        if self.unplayed:
            parts.append(f"{self.unplayed} never played")
        if self.read_failures:
            parts.append("playback failed mid-file")
        if self.file_problem:
            parts.append(self.file_problem)
        return ("DAMAGED: " if self.damaged else "intact: ") + ", ".join(parts)

    def to_json(self) -> dict:
        return {"damaged": self.damaged, "played": self.played, "in_file": self.in_file, "gaps": self.gaps,
                "out_of_order": self.out_of_order, "unplayed": self.unplayed, "read_failures": self.read_failures,
                "file_problem": self.file_problem, "ended": self.ended}
