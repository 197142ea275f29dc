"""SIGINT stops every lmsim command as SIGTERM does, even when it inherited SIGINT ignored: a background job
of a non-interactive shell (``lmsim record x.mcap & ...; kill -INT $!`` in a script) starts that way."""

from __future__ import annotations

import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import free_port

# Starts the command in the background (bash gives it SIGINT ignored), waits for its log line, sends SIGINT
# and reports the exit status; "still running" when it did not stop within 10 s.
SCRIPT = """
sleep 60 & s=$!  # what this shell gives its background jobs: SIGINT (bit 2 of SigIgn) ignored
{cmd} > {log} 2>&1 &
pid=$!
for i in $(seq 1 1200); do grep -q {ready} {log} && break; kill -0 $pid 2>/dev/null || break; sleep 0.05; done
echo "ignored=$(( (0x$(awk '/SigIgn/{{print $2}}' /proc/$s/status) >> 1) & 1 ))"; kill $s
kill -INT $pid
for i in $(seq 1 200); do kill -0 $pid 2>/dev/null || break; sleep 0.05; done
if kill -0 $pid 2>/dev/null; then echo "still running"; kill -KILL $pid; fi
wait $pid; echo "rc=$?"
"""


def _run_in_script(tmp: Path, args: list[str], ready: str, name: str) -> str:
    cmd = shlex.join([sys.executable, "-m", "lmsim_zenoh", *args])
    script = SCRIPT.format(cmd=cmd, log=shlex.quote(str(tmp / f"{name}.log")), ready=shlex.quote(ready))
    out = subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=120, cwd=tmp).stdout
    return out + (tmp / f"{name}.log").read_text()


@pytest.fixture
def endpoint(procs) -> str:
    from conftest import wait_port

    port = free_port()
    procs.start("router", "--listen", f"tcp/127.0.0.1:{port}", name="router")
    wait_port(port)
    return f"tcp/127.0.0.1:{port}"


def test_record_finishes_its_mcap_on_sigint_from_a_script(tmp_path: Path, endpoint: str) -> None:
    from mcap.reader import make_reader

    out = _run_in_script(tmp_path, ["record", str(tmp_path / "x.mcap"), "--connect", endpoint], "recording",
                         "record")
    assert "ignored=1" in out, out  # the shell did start it with SIGINT ignored: the test tests something
    assert "still running" not in out and "rc=0" in out, out
    with open(tmp_path / "x.mcap", "rb") as f:
        assert make_reader(f).get_summary() is not None  # the file was finished (summary and footer written)


@pytest.mark.parametrize("args,ready", [
    (["router", "--listen", "tcp/127.0.0.1:{port}"], "listening"),
    (["filter", "--type", "ekf_slam", "--connect", "{ep}"], "waiting for"),
])
def test_nodes_stop_on_sigint_from_a_script(tmp_path: Path, endpoint: str, args: list[str], ready: str) -> None:
    args = [a.format(port=free_port(), ep=endpoint) for a in args]
    out = _run_in_script(tmp_path, [*args, "--log-level", "debug"], ready, args[0])
    assert "ignored=1" in out and "still running" not in out, out
    assert "rc=0" in out, out


def test_demo_stops_its_nodes_on_sigint_from_a_script(tmp_path: Path) -> None:
    port = free_port()
    out = _run_in_script(tmp_path, ["demo", "--headless", "--steps", "1000000", "--out", str(tmp_path / "o"),
                                    "--listen", f"tcp/127.0.0.1:{port}"], "step ", "demo")
    assert "ignored=1" in out and "still running" not in out, out
    assert "rc=0" in out and "stopping all nodes" in out, out
