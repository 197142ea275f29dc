"""CPU load for tests and benchmarks: N busy-looping processes, bounded in number and in lifetime.

``with hogs(4):`` starts 4 processes that spin (each ends by itself after ``lifetime`` seconds, so a test
killed by a timeout leaves nothing running for long) and stops them by PID when the block ends. No fixed
sleeps: the hogs are running when ``hogs`` returns (each has written its first line).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager

MAX_HOGS = 8
MAX_LIFETIME_S = 1800.0
_SPIN = ("import sys, time\n"
         "end = time.monotonic() + float(sys.argv[1])\n"
         "print('spinning', flush=True)\n"
         "while time.monotonic() < end:\n"
         "    sum(range(10000))\n")


@contextmanager
def hogs(n: int, lifetime: float = 600.0) -> Iterator[list[int]]:
    """Run ``n`` CPU-bound processes (at most MAX_HOGS, each for at most ``lifetime`` s); yields their PIDs."""
    if not 0 <= n <= MAX_HOGS:
        raise ValueError(f"0..{MAX_HOGS} hogs, not {n}")
    lifetime = min(lifetime, MAX_LIFETIME_S)
    ps = [subprocess.Popen([sys.executable, "-c", _SPIN, str(lifetime)], stdout=subprocess.PIPE,
                           stdin=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for _ in range(n)]
    try:
        for p in ps:
            p.stdout.readline()  # running
        yield [p.pid for p in ps]
    finally:
        for p in ps:
            if p.poll() is None:
                os.kill(p.pid, signal.SIGKILL)
            p.wait(10)
            p.stdout.close()


def main() -> int:
    """``python tests/load.py N SECONDS``: N hogs for SECONDS (for manual measurements)."""
    n, secs = int(sys.argv[1]), float(sys.argv[2])

    def on_term(signum: int, frame: object) -> None:
        raise KeyboardInterrupt  # the hogs are stopped by the ``with`` block, not left to their lifetime

    signal.signal(signal.SIGTERM, on_term)
    with hogs(n, secs) as pids:
        print("hogs:", *pids, flush=True)
        try:
            for pid in pids:
                os.waitpid(pid, 0)
        except (KeyboardInterrupt, ChildProcessError):
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
