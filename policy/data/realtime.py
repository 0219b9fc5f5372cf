"""Keep this process's threads off real-time scheduling while it encodes video.

SVT-AV1, lerobot's default video encoder (through PyAV), switches the thread that encodes to
SCHED_FIFO at priority 99 whenever it may (as root, or with CAP_SYS_NICE), and that thread keeps
the policy afterwards, as do the threads it creates. On this 2-core host one busy FIFO thread
starves every other process: the sim thread's 30 Hz tick, the web server, Chromium and a test
suite (a `demos` run left the CI's pytest with a few percent of a core).

`no_realtime()` drops CAP_SYS_NICE from the calling thread's capabilities (threads it creates
inherit that; a program it executes gets its own), so the encoder's request fails (it logs
"Failed to set thread priority" and encodes as before), and puts any real-time thread of this
process back to SCHED_OTHER. It is a no-op for an unprivileged user, and on non-Linux hosts.
"""

from __future__ import annotations

import ctypes
import logging
import os
import sys
from pathlib import Path
from typing import Final

log = logging.getLogger(__name__)

CAP_SYS_NICE: Final = 23  # linux/capability.h
_CAP_VERSION_3: Final = 0x20080522
_REALTIME: Final = {getattr(os, "SCHED_FIFO", 1), getattr(os, "SCHED_RR", 2)}


class _CapHeader(ctypes.Structure):
    _fields_ = [("version", ctypes.c_uint32), ("pid", ctypes.c_int)]


class _CapData(ctypes.Structure):
    _fields_ = [
        ("effective", ctypes.c_uint32),
        ("permitted", ctypes.c_uint32),
        ("inheritable", ctypes.c_uint32),
    ]


def drop_sys_nice() -> bool:
    """Remove CAP_SYS_NICE from the calling thread's effective and permitted sets; True when
    it held it. Raises `OSError` if the kernel refuses."""
    libc = ctypes.CDLL(None, use_errno=True)
    header = _CapHeader(_CAP_VERSION_3, 0)
    data = (_CapData * 2)()
    if libc.capget(ctypes.byref(header), data) != 0:
        raise OSError(ctypes.get_errno(), "capget failed")
    bit = 1 << CAP_SYS_NICE
    if not (data[0].effective | data[0].permitted) & bit:
        return False
    data[0].effective &= ~bit
    data[0].permitted &= ~bit
    if libc.capset(ctypes.byref(header), data) != 0:
        raise OSError(ctypes.get_errno(), "capset failed")
    return True


def timeshare_all_threads() -> int:
    """Put every real-time (FIFO or RR) thread of this process back to SCHED_OTHER; returns
    how many it moved."""
    moved = 0
    for task in Path("/proc/self/task").iterdir():
        tid = int(task.name)
        try:
            if os.sched_getscheduler(tid) in _REALTIME:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                moved += 1
        except (ProcessLookupError, PermissionError):  # the thread ended, or is not ours
            continue
    return moved


def no_realtime() -> None:
    """The calling thread (and the threads it starts) cannot turn real-time, and no thread
    of this process is real-time now. Safe to call often (two syscalls and a /proc scan)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        drop_sys_nice()
    except OSError as e:  # e.g. a seccomp filter: the sweep below still runs
        log.warning("cannot drop CAP_SYS_NICE (%s); resetting real-time threads only", e)
    moved = timeshare_all_threads()
    if moved:
        log.info("moved %d real-time thread(s) back to SCHED_OTHER", moved)


__all__ = ["CAP_SYS_NICE", "drop_sys_nice", "no_realtime", "timeshare_all_threads"]
