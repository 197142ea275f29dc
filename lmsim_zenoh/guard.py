"""``python -m lmsim_zenoh.guard PARENT_PID PROGRAM [ARGS...]``: run PROGRAM so that it gets SIGTERM when
its supervisor dies, even by ``kill -9``.

Linux's parent-death signal (``prctl(PR_SET_PDEATHSIG)``) is set here and survives the ``exec`` into
PROGRAM, so it guards any program a launch file starts (an lmsim node or a filter in another
language) without the unsafe ``preexec_fn`` in a threaded supervisor. Elsewhere PROGRAM just runs.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

PR_SET_PDEATHSIG = 1


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print("usage: python -m lmsim_zenoh.guard PARENT_PID PROGRAM [ARGS...]", file=sys.stderr)
        return 2
    parent, program = int(argv[0]), argv[1:]
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent:  # the supervisor died before the signal was armed
            return 1
    try:
        os.execvp(program[0], program)
    except OSError as e:
        print(f"cannot run {program[0]}: {e.strerror}", file=sys.stderr)
        return 127


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
