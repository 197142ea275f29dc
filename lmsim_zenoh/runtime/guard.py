"""``python -m lmsim_zenoh.runtime.guard PARENT_PID [--cpus 0,2] PROGRAM [ARGS...]``: run PROGRAM so that it gets
SIGTERM when its supervisor dies, even by ``kill -9``, optionally on the given CPUs only.

Linux's parent-death signal (``prctl(PR_SET_PDEATHSIG)``) is set here and survives the ``exec`` into
PROGRAM, so it guards any program a launch file starts (an lmsim node or a filter in another
language) without the unsafe ``preexec_fn`` in a threaded supervisor. Elsewhere PROGRAM just runs.
The CPU affinity (a launch file's ``cpus``) is set the same way, before PROGRAM has a thread of its
own, so every thread it ever starts inherits it.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

PR_SET_PDEATHSIG = 1


def main(argv: list[str]) -> int:
    cpus = None
    if len(argv) > 2 and argv[1] == "--cpus":
        try:
            cpus = {int(c) for c in argv[2].split(",")}
        except ValueError:
            cpus = set()
        argv = [argv[0], *argv[3:]] if cpus else []
    if len(argv) < 2 or not argv[0].isdigit():
        print("usage: python -m lmsim_zenoh.runtime.guard PARENT_PID [--cpus LIST] PROGRAM [ARGS...]", file=sys.stderr)
        return 2
    parent, program = int(argv[0]), argv[1:]
    if cpus is not None:
        try:
            os.sched_setaffinity(0, cpus)
        except OSError as e:  # checked when the launch file was read; the machine may have changed since
            print(f"cannot run {program[0]} on CPUs {argv_cpus(cpus)}: {e.strerror}", file=sys.stderr)
            return 1
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent:  # the supervisor died before the signal was armed
            return 1
    try:
        os.execvp(program[0], program)
    except OSError as e:
        print(f"cannot run {program[0]}: {e.strerror}", file=sys.stderr)
        return 127


def argv_cpus(cpus) -> str:
    """The ``--cpus`` word of a set of CPU numbers."""
    return ",".join(str(c) for c in sorted(cpus))


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
