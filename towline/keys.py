"""MAVLink 2 signing keys: generate, write and load the key file.

The key file holds the 32-byte secret as 64 hexadecimal characters, optionally followed
by one newline (``towline keygen FILE`` writes it). Every process of a run (the server's
payload node, each agent, the monitor) loads the same file. The only I/O here is reading
and writing that one file; the CLI turns a :class:`KeyFileError` into one line and exit
code 2.
"""

from __future__ import annotations

import errno
import logging
import os
import secrets
import stat
from pathlib import Path

logger = logging.getLogger(__name__)

KEY_LEN_BYTES = 32
KEY_HEX_CHARS = 2 * KEY_LEN_BYTES
_MAX_READ_BYTES = 4096  # a key file is 65 bytes; never slurp a huge file by mistake


class KeyFileError(ValueError):
    """A key file that cannot be used; ``str(e)`` is ``"PATH: problem"``."""

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self):  # keep it picklable across processes (custom __init__ signature)
        return (type(self), (self.path, self.problem))


def generate_key() -> bytes:
    """A fresh 32-byte secret from the OS's cryptographic generator (``secrets``)."""
    return secrets.token_bytes(KEY_LEN_BYTES)


def _check_key(key: bytes) -> bytes:
    if not isinstance(key, bytes | bytearray) or len(key) != KEY_LEN_BYTES:
        raise ValueError(f"a signing key is {KEY_LEN_BYTES} bytes, got {type(key).__name__} of length {len(key)}")
    return bytes(key)


def write_key(path: str | os.PathLike[str], key: bytes | None = None, overwrite: bool = False) -> bytes:
    """Write ``key`` (a new one if None) to ``path`` as 64 hex characters and a newline.

    The file is created with mode 0o600 (owner read/write only). An existing file is
    left alone (:class:`KeyFileError` "already exists") unless ``overwrite=True``; an
    overwritten file is reset to mode 0o600 too. Returns the 32-byte key written.
    """
    key = generate_key() if key is None else _check_key(key)
    p = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(p, flags, 0o600)
    except FileExistsError:
        raise KeyFileError(p, "already exists (refusing to overwrite a key; pass overwrite=True)") from None
    except IsADirectoryError:
        raise KeyFileError(p, "is a directory") from None
    except FileNotFoundError:
        raise KeyFileError(p, "no such directory") from None
    except PermissionError:
        raise KeyFileError(p, "permission denied") from None
    except OSError as e:
        raise KeyFileError(p, e.strerror or str(e)) from None
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, (key.hex() + "\n").encode("ascii"))
    finally:
        os.close(fd)
    return key


def load_key(path: str | os.PathLike[str]) -> bytes:
    """Read a key file: exactly 64 hex characters, optionally one trailing newline.

    Returns the 32-byte key. Raises :class:`KeyFileError` naming the path and the problem
    ("no such file", "is a directory", "is a FIFO, not a regular file", "permission denied", "not 64 hex
    characters ..."); a FIFO or device is never opened for a blocking read.  A key readable by group or others
    is accepted with a logged warning (:func:`load_signing_key`, what the CLI loads, refuses it).
    """
    p = Path(path)
    try:
        # O_NONBLOCK: a FIFO (or a device) named as the key must not block the open; only a regular file is read
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise KeyFileError(p, "no such file") from None
    except IsADirectoryError:
        raise KeyFileError(p, "is a directory") from None
    except PermissionError:
        raise KeyFileError(p, "permission denied") from None
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise KeyFileError(p, "is a symlink loop") from None
        raise KeyFileError(p, e.strerror or str(e)) from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        raise KeyFileError(p, f"is {file_kind(mode)}, not a regular file; a key is a file (towline keygen)")
    with os.fdopen(fd, "rb") as f:
        try:
            raw = f.read(_MAX_READ_BYTES + 1)
        except OSError as e:
            raise KeyFileError(p, e.strerror or str(e)) from None
    if raw.endswith(b"\r\n"):
        body = raw[:-2]
    elif raw.endswith(b"\n"):
        body = raw[:-1]
    else:
        body = raw
    hexdigits = b"0123456789abcdefABCDEF"
    if len(body) != KEY_HEX_CHARS or any(c not in hexdigits for c in body):
        if len(raw) > _MAX_READ_BYTES:
            found = f"more than {_MAX_READ_BYTES} bytes"
        elif len(body) != KEY_HEX_CHARS:
            found = f"{len(body)} characters"
        else:
            found = "non-hex characters"
        raise KeyFileError(p, f"not {KEY_HEX_CHARS} hex characters (found {found})")
    if stat.S_IMODE(mode) & 0o077:
        logger.warning("%s: signing key is readable by group/others (mode %o); chmod 600 it", p, stat.S_IMODE(mode))
    return bytes.fromhex(body.decode("ascii"))


def file_kind(mode: int) -> str:
    """What a non-regular file is, for an error message ("a FIFO", "a directory", ...)."""
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):  # fmt: skip
        if test(mode):
            return name
    return "not a regular file"


def load_signing_key(path: str | os.PathLike[str]) -> bytes:
    """A key a run may sign with (issue 15; what the CLI's ``--key`` options load): :func:`load_key`, and refused
    (:class:`KeyFileError`) if others may read it (mode bits for group/others: anyone who reads it can forge the
    stream) or if it is one byte repeated (all zeros: no secret at all)."""
    key = load_key(path)
    mode = stat.S_IMODE(os.stat(path).st_mode)
    if mode & 0o077:
        raise KeyFileError(path, f"readable or writable by group/others (mode {mode:o}); chmod 600 it")
    if len(set(key)) == 1:
        raise KeyFileError(path, f"is one byte repeated ({key[:1].hex()} x {KEY_LEN_BYTES}): not a secret; "
                                 "write a new one with towline keygen")  # fmt: skip
    return key
