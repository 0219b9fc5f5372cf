"""How busy the host was while a benchmark ran: CPU time the hypervisor stole from this VM.

On a shared VM the same code swings 2-3x in wall time with the neighbours' load; the steal
share of the CPUs' time tells a quiet run from a crowded one. Linux only (`/proc/stat`);
elsewhere `cpu_times` returns zeros and the share reads 0.
"""

from __future__ import annotations

from pathlib import Path

_STAT = Path("/proc/stat")


def cpu_times() -> tuple[int, int]:
    """(steal, total) jiffies of all CPUs since boot; (0, 0) without /proc/stat."""
    if not _STAT.exists():
        return 0, 0
    with _STAT.open() as f:
        fields = [int(x) for x in f.readline().split()[1:9]]  # user .. steal
    return fields[7], sum(fields)


def steal_share(before: tuple[int, int], after: tuple[int, int]) -> float:
    """Share of the CPUs' time stolen by the hypervisor between two `cpu_times()` [0..1]."""
    total = after[1] - before[1]
    return (after[0] - before[0]) / total if total > 0 else 0.0
