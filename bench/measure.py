"""What the benchmarks read off running processes."""

from __future__ import annotations

from pathlib import Path


def rss_mib(pid: int) -> float:
    """A process's resident memory, in MiB (0 once it has exited)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return 0.0
    for line in text.splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0
