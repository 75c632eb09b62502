"""Result files (summaries, traces, logs other processes read while a run goes on): written whole or not at all,
and a failed write (disk full, a file-size limit, a read-only mount, no permission) said as what it is.

Issue 15, class 9: a full filesystem once ended in tracebacks, 0-byte files and a complete summary.json beside a
truncated trace.npz.  Every result file goes through ``write_atomic``: a sibling temporary file renamed over the
path once complete, the temporary removed when the write fails, and the failure raised as one
``OutputWriteError`` naming the file; the writers then keep what was complete and mark what is not."""

from __future__ import annotations

import errno
import json
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

# what an output device says when it cannot take a file: full, over a size limit or quota, read-only, refused
OUTPUT_ERRNOS = frozenset({errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM})


class OutputWriteError(OSError):
    """A result file could not be written: ``filename`` which, ``strerror`` why; nothing of it was left behind."""

    def __str__(self) -> str:
        return f"could not write {self.filename}: {self.strerror}"


def is_output_error(exc: BaseException) -> bool:
    """Whether ``exc`` is a failure of the output device (``OUTPUT_ERRNOS``) rather than of the program."""
    return isinstance(exc, OutputWriteError) or (isinstance(exc, OSError) and exc.errno in OUTPUT_ERRNOS)


def write_atomic(path: Path, write: Callable[[BinaryIO], None]) -> None:
    """``write(f)`` into a sibling temporary file, renamed over ``path`` once complete: a reader never sees half
    of it, and a failed write leaves neither half a file nor the temporary (``OutputWriteError``)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            write(f)
        tmp.replace(path)
    except OSError as exc:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise OutputWriteError(exc.errno or errno.EIO, exc.strerror or str(exc), str(path)) from exc


def write_json_atomic(path: Path, obj, indent: int | None = None) -> None:
    """``obj`` as JSON to ``path``, whole or not at all (``write_atomic``)."""
    text = (json.dumps(obj, indent=indent) + "\n").encode()
    write_atomic(path, lambda f: f.write(text))
