"""A child process that dies with its parent (issue 15): ``kill -9`` of ``towline run`` must not leave its
server and agents running under PID 1, holding the ports and growing their logs.

``die_with_parent`` asks the kernel (Linux ``prctl(PR_SET_PDEATHSIG)``) to send the calling process a signal
when its parent goes away, however it goes: the child's own SIGTERM handling then stops it cleanly and
flushes what it had (the server its truth, statistics and tlog; an agent its statistics).  Call it in the
child between fork and exec (``subprocess.Popen(preexec_fn=...)``: the setting survives the exec) or first
thing in a process that must not outlive whoever started it.  The kernel ties the signal to the *thread*
that forked: fork from a thread that lives as long as the children should.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys

PR_SET_PDEATHSIG = 1  # linux/prctl.h


class LifelineError(OSError):
    """The parent-death signal could not be set (not Linux, or the call failed)."""


def die_with_parent(sig: int = signal.SIGTERM, parent_pid: int | None = None) -> None:
    """Have the kernel send ``sig`` to this process when its parent dies.  ``parent_pid``: the parent's pid as
    the parent saw it before the fork; if the parent is already gone (the child was re-parented between the
    fork and this call, which the kernel's setting cannot catch), ``sig`` is sent at once.  Raises
    :class:`LifelineError` where the kernel has no such setting."""
    if not sys.platform.startswith("linux"):
        raise LifelineError(f"die_with_parent needs Linux's prctl(PR_SET_PDEATHSIG), not {sys.platform}")
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
        err = ctypes.get_errno()
        raise LifelineError(err, f"prctl(PR_SET_PDEATHSIG): {os.strerror(err)}")
    if parent_pid is not None and os.getppid() != parent_pid:
        os.kill(os.getpid(), sig)
