"""Nothing listens beyond loopback by default: the live demo with its viewer serving (no display), checked
with the sockets of the run's own processes; --serve-host opens the viewer to other machines on purpose."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

from conftest import free_port, wait_for


def _descendants(pid: int) -> set[int]:
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        out.add(p)
        try:
            kids = Path(f"/proc/{p}/task/{p}/children").read_text().split()
        except OSError:
            continue
        todo += [int(k) for k in kids]
    return out


def _listening(pids: set[int]) -> list[tuple[str, int]]:
    """(local address, pid) of every listening TCP socket and bound UDP socket of ``pids``."""
    r = subprocess.run(["ss", "-H", "-lntup"], capture_output=True, text=True, timeout=10)
    out = []
    for line in r.stdout.splitlines():
        cols = line.split()
        owners = {int(p) for p in re.findall(r"pid=(\d+)", line)}
        if owners & pids:
            out.append((cols[4], next(iter(owners & pids))))
    return out


def _loopback(addr: str) -> bool:
    host = addr.rsplit(":", 1)[0].strip("[]")
    return host.startswith("127.") or host in ("::1", "localhost")


def test_the_live_demo_listens_on_loopback_only(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    grpc, web = free_port(), free_port()
    cfg = tmp_path / "live.toml"
    cfg.write_text('scenario = "scenarios/default.toml"\n'
                   '[[node]]\nname = "sim"\ncommand = "sim"\n'
                   '[[node]]\nname = "filters"\ncommand = "filter"\nargs = ["--type", "ekf_slam,naive"]\n'
                   f'[[node]]\nname = "viewer"\ncommand = "viewer"\n'
                   f'options = {{ grpc_port = {grpc}, web_port = {web} }}\n'
                   '[[node]]\nname = "trajectory"\ncommand = "trajectory"\nwait_for = ["sim", "filters", "viewer"]\n')
    demo = subprocess.Popen([sys.executable, "-m", "lmsim_zenoh", "demo", "--config", str(cfg), "--listen",
                             f"tcp/127.0.0.1:{free_port()}"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, env=env, cwd=tmp_path, start_new_session=True)
    log: list[str] = []
    threading.Thread(target=lambda: log.extend(demo.stderr), daemon=True).start()
    try:
        wait_for(lambda: any("serving on 127.0.0.1" in ln for ln in log), 90, "the viewer to serve")
        wait_for(lambda: any("started trajectory" in ln for ln in log), 60, "every node to start")
        pids = _descendants(demo.pid)
        socks = _listening(pids)
        ports = {int(a.rsplit(":", 1)[1]) for a, _ in socks}
        assert {grpc, web} <= ports, socks  # the viewer's server is among them
        assert socks and all(_loopback(a) for a, _ in socks), socks
    finally:
        os.killpg(demo.pid, signal.SIGTERM)
        try:
            demo.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(demo.pid, signal.SIGKILL)
            demo.wait(5)
    assert demo.returncode == 0, "".join(log)[-3000:]


def test_serve_host_opens_the_viewer_on_purpose(procs, router):
    grpc, web = free_port(), free_port()
    v = procs.start("viewer", "--serve", "--serve-host", "0.0.0.0", "--grpc-port", str(grpc), "--web-port", str(web),
                    "--connect", router, name="viewer")
    wait_for(lambda: "serving on 0.0.0.0" in procs.log(v), 60, "the viewer to serve")
    assert "reachable from other machines, no authentication" in procs.log(v)
    socks = _listening(_descendants(v.pid))
    assert {a.rsplit(":", 1)[1] for a, _ in socks if not _loopback(a)} >= {str(grpc), str(web)}, socks
    assert procs.stop(v) == 0, procs.log(v)
    wait_for(lambda: not _listening(_descendants(v.pid)), 10, "the viewer's server to stop with it")
