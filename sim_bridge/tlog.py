"""The run's MAVLink telemetry log (``telemetry.tlog``), in the format MAVProxy writes and
pymavlink's tools read (``mavlogdump.py``): each record is the 8-byte big-endian
microseconds-since-Unix-epoch timestamp followed by the raw MAVLink frame(s) of one
datagram.  Flushed at least once a second so a crash loses at most that much."""

from __future__ import annotations

import struct
import threading
import time
from pathlib import Path


class TlogWriter:
    def __init__(self, path: Path, flush_interval_s: float = 1.0):
        self.path = Path(path)
        self._fh = open(self.path, "ab", buffering=1 << 16)  # noqa: SIM115 - closed in close()
        self._lock = threading.Lock()
        self._flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self.records = 0
        self.bytes = 0

    def write(self, datagram: bytes, wall_time_s: float | None = None) -> None:
        """Record one datagram (sent or received) with its wall-clock time."""
        t_us = int((time.time() if wall_time_s is None else wall_time_s) * 1e6)
        with self._lock:
            if self._fh.closed:
                return
            self._fh.write(struct.pack(">Q", t_us))
            self._fh.write(datagram)
            self.records += 1
            self.bytes += len(datagram) + 8
            now = time.monotonic()
            if now - self._last_flush >= self._flush_interval_s:
                self._fh.flush()
                self._last_flush = now

    def flush(self) -> None:
        with self._lock:
            if not self._fh.closed:
                self._fh.flush()

    def close(self) -> None:
        with self._lock:
            if not self._fh.closed:
                self._fh.flush()
                self._fh.close()

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
