"""How heavy is the viewer's .rrd? Feeds a recorded run to the viewer's logger as a live or a headless run would.

Reads an MCAP recording (``lmsim demo --headless --mcap``; made here when --mcap is not given), hands its
messages to :class:`~lmsim_zenoh.tools.rerun_log.SimViewer` on a simulated clock (the messages of step k
arrive at k / --rate seconds; the viewer drains --fps times a second, as the viewer node does), saves the
recording and prints its size and the chunk count of ``rerun rrd stats``. The same recording fed to two
versions of the logger gives comparable figures without a 100 s live run.

    python benchmarks/rrd_size.py --rate 20 --out /tmp/live.rrd            # a live run (20 steps/s)
    python benchmarks/rrd_size.py --rate 1000 --out /tmp/headless.rrd      # a headless run
"""

from __future__ import annotations

import argparse
import logging
import re
import subprocess
import sys
import tempfile
from pathlib import Path

log = logging.getLogger("bench.rrd")


def make_recording(path: Path, steps: int, seed: int) -> None:
    argv = [sys.executable, "-m", "lmsim_zenoh", "demo", "--headless", "--steps", str(steps), "--seed", str(seed),
            "--out", str(path.parent / "out"), "--mcap", str(path), "--log-level", "warning"]
    subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=300)


def feed(mcap: Path, out: Path, rate: float, fps: float, viewer_kw: dict) -> str:
    import rerun as rr

    from lmsim_zenoh.tools.mcap_io import read_messages
    from lmsim_zenoh.tools.rerun_log import SimViewer, ViewerOptions
    from lmsim_zenoh.wire import protocol as P

    now = [0.0]
    rec = rr.RecordingStream("lmsim")
    rec.save(str(out))
    v = SimViewer(rec, ViewerOptions(**viewer_kw), clock=lambda: now[0])
    v.start()
    msgs = []
    for m in read_messages(mcap):
        try:
            msgs.append((m.key, P.decode(m.key, m.payload)))
        except (KeyError, P.DecodeError):
            continue
    # In step order, as they arrive live (a fast run's file has the filter states trailing the truth).
    msgs.sort(key=lambda km: getattr(km[1], "step", 0))
    next_drain = 0.0
    for key, msg in msgs:
        at = getattr(msg, "step", 0) / rate
        while at >= next_drain:  # the drains due before this message arrives
            now[0] = next_drain
            v.drain()
            next_drain += 1.0 / fps
        v.push(key, msg)
    now[0] = next_drain
    v.drain()
    close = getattr(v, "close", None)
    if close is not None:
        close()
    rec.flush(timeout_sec=10)
    rec.disconnect()
    return v.summary()


def chunk_count(path: Path) -> int:
    from lmsim_zenoh.nodes.viewer import _rerun_binary

    p = subprocess.run([_rerun_binary(), "rrd", "stats", str(path)], capture_output=True, text=True, check=True)
    m = re.search(r"^num_chunks = ([\d\s]+?)$", p.stdout, re.M)
    if m is None:
        raise RuntimeError(f"no num_chunks in `rerun rrd stats`:\n{p.stdout[:2000]}")
    return int(re.sub(r"\s", "", m.group(1)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mcap", type=Path, default=None, help="recording to feed (default: a new headless run)")
    ap.add_argument("--steps", type=int, default=2000, help="steps of the run made without --mcap")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rate", type=float, default=20.0, help="steps/s of the run fed (live: 20)")
    ap.add_argument("--fps", type=float, default=30.0, help="drains per second (the viewer node's --fps)")
    ap.add_argument("--out", type=Path, required=True, help="the .rrd to write")
    ap.add_argument("--set", nargs="*", default=[], metavar="OPTION=VALUE",
                    help="ViewerOptions fields, e.g. every=10 batch_s=2 (numbers)")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    kw = {k: float(v) if "." in v else int(v) for k, v in (s.split("=", 1) for s in a.set)}
    with tempfile.TemporaryDirectory(prefix="lmsim-rrd-bench-") as tmp:
        mcap = a.mcap
        if mcap is None:
            mcap = Path(tmp) / "run.mcap"
            make_recording(mcap, a.steps, a.seed)
        summary = feed(mcap, a.out, a.rate, a.fps, kw)
    log.info("%s: %.2f MB, %d chunks (rerun rrd stats) at %.0f steps/s; %s", a.out, a.out.stat().st_size / 1e6,
             chunk_count(a.out), a.rate, summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
