"""Helper processes die with the service: a parent-death signal and a watch on the service's pid.

When the service's main process is killed (SIGKILL, a forced second Ctrl-C) its
workers would otherwise keep computing for as long as their tasks run.  Every
helper process (a pool worker) calls :func:`die_with`
first: on Linux the kernel sends it SIGKILL when its parent exits
(``prctl(PR_SET_PDEATHSIG)`` through ctypes; with forkserver the parent is the
fork server, which exits with the service), and a daemon thread also checks
the service's pid twice a second and exits the process once it is gone (the
portable fallback; it runs whenever the worker's code releases the GIL).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys
import threading
import time

__all__ = ["die_with"]

_PR_SET_PDEATHSIG = 1
_POLL_S = 0.5


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, dead but not yet reaped, counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0] != b"Z"
    except FileNotFoundError:
        return False
    except OSError:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True


def _watch(pid: int) -> None:
    while _alive(pid):
        time.sleep(_POLL_S)
    os._exit(1)


def die_with(pid: int) -> None:
    """Make this process exit when its parent dies (Linux) or when process ``pid`` is gone (anywhere)."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    threading.Thread(target=_watch, args=(pid,), name="lifeline", daemon=True).start()
