"""ROS_DOMAIN_ID allocation for test processes: every test module gets an ID no other live process holds.

An ID is held by an exclusive ``fcntl`` lock on ``$TMPDIR/tsm-ros-domain-<id>.lock``, kept open for the
life of the process and released by the kernel when the process ends (also on SIGKILL), so parallel test
runs on one host never share a domain, and two modules of one run never share one either. IDs come from
1..101, the range whose DDS ports stay clear of Linux's ephemeral ports.
"""

import fcntl
import os
import tempfile

FIRST, LAST = 1, 101
_held = {}  # id -> open lock file (kept open: closing it would release the lock)


def allocate(name):
    """A domain ID for ``name`` (a module), the same on every call from this process."""
    if name in _held:
        return _held[name][0]
    start = os.getpid() % (LAST - FIRST + 1)
    for k in range(LAST - FIRST + 1):
        dom = FIRST + (start + k) % (LAST - FIRST + 1)
        fh = open(os.path.join(tempfile.gettempdir(), f"tsm-ros-domain-{dom}.lock"), "w")
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            continue
        _held[name] = (dom, fh)
        return dom
    raise RuntimeError(f"no free ROS_DOMAIN_ID in {FIRST}..{LAST}: every one is locked by another process")
