"""``mission.json``, the run's mission window on the payload stream's clock: one home for its keys.

``towline run`` writes it once every agent is ready (``mission.run.mission_window``); the agents
(``agents.process.options``), the simulation server (an airborne start held until the mission start, the
stream outages placed on its clock) and the run's summary read it.  Keys (seconds of the stream clock):
``mission_start_s`` (the laws take over), ``mission_end_s`` (the plan ends; the landing starts, if any) and,
for a ground start, ``lift_start_s`` (the lift's schedule)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from towline.jsonfile import write_json_atomic


@dataclass(frozen=True)
class MissionWindow:
    mission_start_s: float
    mission_end_s: float | None = None
    lift_start_s: float | None = None  # ground starts only

    def to_dict(self) -> dict:
        d = {"mission_start_s": self.mission_start_s, "mission_end_s": self.mission_end_s}
        if self.lift_start_s is not None:
            d = {"lift_start_s": self.lift_start_s, **d}
        return d

    @classmethod
    def from_dict(cls, d, source: str = "mission.json") -> MissionWindow:
        """The window of a parsed ``mission.json``; ``ValueError`` naming the key if one is missing or no time."""
        if not isinstance(d, dict):
            raise ValueError(f"{source}: not a JSON object")

        def seconds(key: str, required: bool) -> float | None:
            v = d.get(key)
            if v is None and not required:
                return None
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{source}: {key} must be a finite number of seconds, not {v!r}")
            return float(v)

        return cls(seconds("mission_start_s", True), seconds("mission_end_s", False), seconds("lift_start_s", False))


def read_mission_window(path: Path) -> MissionWindow | None:
    """The window in ``path``, None while the file is not there (or, written by another process, not whole)."""
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return MissionWindow.from_dict(d, str(path))


def write_mission_window(path: Path, window: MissionWindow) -> None:
    """Whole or not at all: the readers poll for the file."""
    write_json_atomic(path, window.to_dict())
