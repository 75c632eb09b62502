"""The run's MAVLink telemetry log (``telemetry.tlog``), in the format MAVProxy writes and
pymavlink's tools read (``mavlogdump.py``): each record is the 8-byte big-endian
microseconds-since-Unix-epoch timestamp followed by the raw MAVLink frame(s) of one
datagram.  Flushed at least once a second so a crash loses at most that much.

Each message once, as a ground station's log holds it: a datagram that several autopilots receive (pymavlink's
``udpin`` sends a GCS's every message to all the vehicles it has heard, so one DO_SET_MODE reached six autopilots
and was logged six times) is written the first time only.  The same bytes again within ``DUPLICATE_WINDOW_S`` are
the same transmission -- a sender's own repeat carries a new sequence number, and one sender's sequence wraps after
256 messages, not within milliseconds -- and are counted in ``duplicates`` instead.

A write the device refuses (disk full, a file-size limit) stops the log, never the run: the vehicles are flying.
What was flushed before stays (whole records up to the last flush, at most the partial record of the failed
buffer after them: pymavlink's readers stop there), ``error`` says why, and the server's statistics carry it
(issue 15, class 9)."""

from __future__ import annotations

import logging
import struct
import threading
import time
from collections import OrderedDict
from pathlib import Path

log = logging.getLogger(__name__)

DUPLICATE_WINDOW_S = 0.05  # one datagram fanned out to several receivers arrives within a poll or two (~1 ms)
RECENT_MAX = 256  # datagrams remembered for that check (a few ms of a fleet's traffic at most)


class TlogWriter:
    def __init__(self, path: Path, flush_interval_s: float = 1.0):
        self.path = Path(path)
        self._fh = open(self.path, "ab", buffering=1 << 16)  # noqa: SIM115 - closed in close()
        self._lock = threading.Lock()
        self._flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self.records = 0
        self.bytes = 0
        self.error: str | None = None  # why the log stopped early (the device refused a write), else None
        self.duplicates = 0  # datagrams not written again: the same bytes within DUPLICATE_WINDOW_S
        self._recent: OrderedDict[bytes, float] = OrderedDict()  # datagram -> monotonic time first written

    def write(self, datagram: bytes, wall_time_s: float | None = None) -> None:
        """Record one datagram (sent or received) with its wall-clock time."""
        t_us = int((time.time() if wall_time_s is None else wall_time_s) * 1e6)
        with self._lock:
            if self._fh.closed or self._seen(bytes(datagram)):
                return
            try:
                self._fh.write(struct.pack(">Q", t_us))
                self._fh.write(datagram)
                self.records += 1
                self.bytes += len(datagram) + 8
                now = time.monotonic()
                if now - self._last_flush >= self._flush_interval_s:
                    self._fh.flush()
                    self._last_flush = now
            except OSError as exc:
                self._stop(exc)

    def _seen(self, datagram: bytes) -> bool:
        """``datagram`` was written less than ``DUPLICATE_WINDOW_S`` ago (counted); else remembered now."""
        now = time.monotonic()
        first = self._recent.get(datagram)
        if first is not None and now - first < DUPLICATE_WINDOW_S:
            self.duplicates += 1
            return True
        self._recent[datagram] = now
        self._recent.move_to_end(datagram)
        while len(self._recent) > RECENT_MAX or (self._recent and now - next(iter(self._recent.values())) > 1.0):
            self._recent.popitem(last=False)
        return False

    def flush(self) -> None:
        with self._lock:
            self._flush()

    def close(self) -> None:
        with self._lock:
            self._flush()
            self._close_quietly()

    def _flush(self) -> None:
        if not self._fh.closed:
            try:
                self._fh.flush()
            except OSError as exc:
                self._stop(exc)

    def _stop(self, exc: OSError) -> None:
        """The device refused a write: the log ends here (once, loudly), the caller goes on."""
        self.error = exc.strerror or str(exc)
        log.error("telemetry log %s stopped after %d records: %s (the run goes on without it)", self.path,
                  self.records, self.error)  # fmt: skip
        self._close_quietly()

    def _close_quietly(self) -> None:
        try:
            self._fh.close()  # flushes what is buffered: refused again, and nothing more to do about it
        except OSError:
            pass

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
