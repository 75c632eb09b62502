"""The shipped scenarios (``mission/scenarios/*.toml``) and name resolution."""

from __future__ import annotations

from pathlib import Path

from towline import scenario as schema

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"


def shipped() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load_scenario(
    name_or_path: str, overrides: list[str] | tuple[str, ...] = (), sitl: bool = False
) -> schema.Scenario:
    """A shipped name (``ch2_underactuated``) or a path, with ``--set`` overrides applied (``sitl``: the
    scenario's own ``sitl.set`` first, see ``towline.scenario.load``)."""
    return schema.load(schema.resolve(name_or_path, SCENARIO_DIR), overrides, sitl)
