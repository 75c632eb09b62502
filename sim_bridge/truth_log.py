"""The server's truth log: what really happened, at ``truth_rate_hz``, for the summary, the report and the tests.

Nothing lost (issue 7): the rows are flushed as they come, one uncompressed chunk ``truth.d/NNNNN.npz`` of the
rows since the last one at every statistics interval (by a background thread, off the real-time loop); at the
close ``truth.npz`` is written whole and the chunks removed.  A server killed before that leaves the chunks, and
``load_truth`` reads either.  A device that refuses the writes (issue 15, class 9) leaves what was complete and
says which file it refused in ``incomplete``."""

from __future__ import annotations

import logging
import shutil
import threading
import zipfile
from pathlib import Path

import numpy as np

from towline.jsonfile import OutputWriteError, write_atomic

log = logging.getLogger(__name__)

TRUTH_KEYS = ("t_s", "payload", "vehicle_pos", "vehicle_quat", "tension", "force")
# the winch leader adds: its body state (13,) and its three cables' applied tensions (N) and lengths (m)
WINCH_TRUTH_KEYS = ("leader_body", "winch_tension", "winch_length")


class TruthLog:
    """Rows of ``keys`` (``rows[key]``: one entry per logged step), flushed to ``out_dir`` (None: kept in memory)."""

    def __init__(self, out_dir: Path | None, keys: tuple[str, ...]):
        self.out_dir = out_dir
        self.rows: dict[str, list] = {k: [] for k in keys}
        self.chunk_ends: list[int] = []  # the row count at the end of every chunk handed to the writer
        self.incomplete: dict[str, str] = {}  # file -> why the device refused it
        self._flushed = 0
        self._writer: threading.Thread | None = None

    def append(self, **row) -> None:
        for k, v in row.items():
            self.rows[k].append(v)

    def __len__(self) -> int:
        return len(self.rows["t_s"])

    def flush_chunk(self) -> None:
        """Hand the rows since the last chunk to a writer thread (a previous write still running is waited for:
        never two at once)."""
        n = len(self)
        if self.out_dir is None or n == self._flushed:
            return
        rows = {k: v[self._flushed : n] for k, v in self.rows.items()}  # list slices: cheap, the loop goes on
        self._flushed = n
        path = self.out_dir / "truth.d" / f"{len(self.chunk_ends):05d}.npz"
        self.chunk_ends.append(n)
        self.wait()

        def write() -> None:
            try:
                path.parent.mkdir(exist_ok=True)
                write_atomic(path, lambda f: np.savez(f, **{k: np.array(v) for k, v in rows.items()}))
            except OSError as e:  # a kill now would lose these rows; truth.npz at the close may still hold them
                self.incomplete["truth.d"] = e.strerror or str(e)
                log.warning("truth chunk %s not written: %s", path, e)

        self._writer = threading.Thread(target=write, name="truth-flush", daemon=True)
        self._writer.start()

    def wait(self) -> None:
        """Until the chunk being written (if any) is on disk."""
        if self._writer is not None:
            self._writer.join()

    def close(self) -> None:
        """The tail as a chunk first (cheap: a kill during the big write loses nothing), then ``truth.npz`` whole
        and the chunks removed; refused (disk full), the chunks stay and ``incomplete`` says so."""
        self.wait()
        if self.out_dir is None or not len(self):
            return
        self.flush_chunk()
        self.wait()
        try:
            arrays = {k: np.array(v) for k, v in self.rows.items()}
            write_atomic(self.out_dir / "truth.npz", lambda f: np.savez_compressed(f, **arrays))
            shutil.rmtree(self.out_dir / "truth.d", ignore_errors=True)
            self.incomplete.pop("truth.d", None)  # the whole truth is written: the chunks do not matter
        except OutputWriteError as e:
            self.incomplete["truth.npz"] = e.strerror
            log.error("%s: the truth is left in %s", e, self.out_dir / "truth.d")


def load_truth(sim_dir: Path) -> dict[str, np.ndarray]:
    """The server's truth log from ``sim_dir``: ``truth.npz``, or (a server killed before it
    wrote that) its flushed chunks ``truth.d/*.npz`` concatenated. Raises FileNotFoundError if
    neither is there."""
    sim_dir = Path(sim_dir)
    whole = sim_dir / "truth.npz"
    if whole.exists():
        with np.load(whole) as z:
            return {k: z[k] for k in z.files}
    parts = []
    for f in sorted((sim_dir / "truth.d").glob("[0-9]*[0-9].npz")):  # not the *.npz.tmp of a write cut short
        try:
            with np.load(f) as z:
                parts.append({k: z[k] for k in z.files})
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:  # damaged: skip it, keep the rest
            log.warning("%s: unreadable truth chunk (%s): skipped", f, e)
    if not parts:
        raise FileNotFoundError(2, "no truth recorded (neither truth.npz nor truth.d/)", str(whole))
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
