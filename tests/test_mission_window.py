"""mission.json, the run's mission window (towline.mission_window): what the launcher writes, every reader reads."""

from __future__ import annotations

import json
import math

import pytest

from towline.mission_window import MissionWindow, read_mission_window, write_mission_window


@pytest.mark.parametrize("w", [MissionWindow(12.5, 32.5), MissionWindow(40.0, 60.0, 20.0), MissionWindow(3.0)])
def test_a_written_window_reads_back_the_same(tmp_path, w):
    path = tmp_path / "mission.json"
    write_mission_window(path, w)
    assert read_mission_window(path) == w
    assert ("lift_start_s" in json.loads(path.read_text())) == (w.lift_start_s is not None)  # airborne: no lift key


def test_no_file_yet_is_none_and_half_a_file_is_none(tmp_path):
    path = tmp_path / "mission.json"
    assert read_mission_window(path) is None
    path.write_text('{"mission_start_s": 1')  # another process mid-write (the launcher writes atomically)
    assert read_mission_window(path) is None


@pytest.mark.parametrize(("d", "key"), [({"mission_end_s": 3.0}, "mission_start_s"),
                                        ({"mission_start_s": "soon"}, "mission_start_s"),
                                        ({"mission_start_s": math.inf}, "mission_start_s"),
                                        ({"mission_start_s": True}, "mission_start_s"),
                                        ({"mission_start_s": 1.0, "lift_start_s": [0]}, "lift_start_s")])  # fmt: skip
def test_a_bad_window_names_the_key(d, key):
    with pytest.raises(ValueError, match=key):
        MissionWindow.from_dict(d)
    with pytest.raises(ValueError, match="not a JSON object"):
        MissionWindow.from_dict([1, 2])
