"""JSON files other processes read while a run goes on (the server's ready file, the launcher's mission
and summary files): written whole or not at all."""

from __future__ import annotations

import json
from pathlib import Path


def write_json_atomic(path: Path, obj, indent: int | None = None) -> None:
    """``obj`` as JSON to ``path`` through a sibling temporary file and a rename, so a reader that polls for the
    file never sees half of it."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=indent) + "\n")
    tmp.replace(path)
