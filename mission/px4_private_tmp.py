"""Start a PX4 SITL instance with a ``/tmp`` of its own, so that two runs side by side never meet there.

PX4's POSIX build keeps its per-instance lock and its command socket at fixed paths, ``/tmp/px4_lock-<i>`` and
``/tmp/px4-sock-<i>`` (platforms/posix/src/px4/common/main.cpp, px4_daemon): a second run's instance ``i`` finds
the first run's lock and refuses to start ("PX4 server already running for instance i"), even when each run sits
in its own network namespace.  This launcher, run as ``python -m mission.px4_private_tmp --keep DIR ... --
COMMAND...``, gives the command a mount namespace of its own (``unshare(CLONE_NEWNS)``, mounts made private)
with an empty tmpfs over ``/tmp``, binds back the ``--keep`` directories that lie under ``/tmp`` (the run's
output, a build kept there) and then executes the command in its place (same pid, so signals reach PX4).  PX4's
own ``px4-<module>`` clients, started by its start-up script, inherit the namespace and find the socket.

It needs CAP_SYS_ADMIN (root, as on these machines and in CI).  Without it the command runs with the machine's
``/tmp``, after one line on stderr saying so: a single run is unaffected, two runs at once then collide.
"""

from __future__ import annotations

import ctypes
import os
import sys

CLONE_NEWNS = 0x00020000  # <linux/sched.h>
MS_BIND = 0x1000  # <linux/mount.h>
MS_REC = 0x4000
MS_PRIVATE = 1 << 18
MNT_DETACH = 2
TMPFS_OPTIONS = b"mode=1777,size=64m"  # PX4 puts a lock file and a socket there: a few bytes


def _libc():
    libc = ctypes.CDLL(None, use_errno=True)
    libc.unshare.argtypes = [ctypes.c_int]
    libc.mount.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_char_p, ctypes.c_ulong, ctypes.c_char_p]
    libc.umount2.argtypes = [ctypes.c_char_p, ctypes.c_int]
    return libc


def _check(rc: int, what: str) -> None:
    if rc != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"{what}: {os.strerror(err)}")


def _under_tmp(keep: list[str]) -> list[str]:
    """The ``keep`` directories below /tmp, relative to it, resolved now (they vanish under the tmpfs), without
    those inside another (one bind carries both)."""
    rels = []
    for p in keep:
        real = os.path.realpath(p)
        rel = os.path.relpath(real, "/tmp")
        if rel != "." and not rel.startswith(".." + os.sep) and rel != ".." and os.path.isdir(real):
            rels.append(rel)
    rels.sort(key=len)
    out: list[str] = []
    for r in rels:
        if not any(r == o or r.startswith(o + os.sep) for o in out):
            out.append(r)
    return out


def private_tmp(keep: list[str]) -> None:
    """Give this process (and what it executes next) an empty ``/tmp`` with ``keep``'s directories below /tmp
    bound back at their paths.  Raises OSError (nothing changed that a caller could see) if it cannot."""
    rels = _under_tmp(keep)
    libc = _libc()
    _check(libc.unshare(CLONE_NEWNS), "unshare(CLONE_NEWNS)")
    _check(libc.mount(None, b"/", None, MS_REC | MS_PRIVATE, None), "making the mounts private")
    old = os.open("/tmp", os.O_PATH | os.O_DIRECTORY)  # the machine's /tmp, still reachable under the tmpfs
    try:
        _check(libc.mount(b"tmpfs", b"/tmp", b"tmpfs", 0, TMPFS_OPTIONS), "mounting a tmpfs on /tmp")
        try:
            for rel in rels:
                target = os.path.join("/tmp", rel)
                os.makedirs(target, exist_ok=True)
                source = f"/proc/self/fd/{old}/{rel}"
                _check(libc.mount(source.encode(), target.encode(), None, MS_BIND | MS_REC, None), f"binding {target}")
        except OSError:
            libc.umount2(b"/tmp", MNT_DETACH)  # back to the machine's /tmp, whole, rather than half of it
            raise
    finally:
        os.close(old)


def main(argv: list[str]) -> None:
    if "--" not in argv:
        sys.exit("usage: python -m mission.px4_private_tmp [--keep DIR]... -- COMMAND [ARG]...")
    split = argv.index("--")
    opts, command = argv[:split], argv[split + 1 :]
    if not command or len(opts) % 2 or any(o != "--keep" for o in opts[::2]):
        sys.exit("usage: python -m mission.px4_private_tmp [--keep DIR]... -- COMMAND [ARG]...")
    try:
        private_tmp(opts[1::2])
    except OSError as exc:
        print(f"px4_private_tmp: {exc}; {command[0]} runs with the machine's /tmp (two runs at once would collide "
              f"on /tmp/px4_lock-<instance>)", file=sys.stderr)  # fmt: skip
    os.execv(command[0], command)


if __name__ == "__main__":
    main(sys.argv[1:])
