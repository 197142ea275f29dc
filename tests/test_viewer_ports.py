"""A second ``lmsim viewer --serve`` whose ports are taken says so and serves on free ones (its server would
die on the taken port while it logged to the first viewer's as if its own: two runs in one web viewer)."""

from __future__ import annotations

import re
import socket

from conftest import Procs, free_port, wait_for


def test_taken_ports_are_said_and_free_ones_served(procs: Procs, router: str) -> None:
    grpc, web = free_port(), free_port()
    with socket.socket() as first:  # whoever holds the gRPC port (another viewer's server)
        first.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        first.bind(("127.0.0.1", grpc))
        first.listen()
        p = procs.start("viewer", "--serve", "--grpc-port", str(grpc), "--web-port", str(web), "--nice", "0",
                        "--connect", router, name="viewer")
        wait_for(lambda: "in a browser" in procs.log(p), 60, "the viewer to serve")
        log = procs.log(p)
        assert f"port {grpc} on 127.0.0.1 is taken" in log, log
        served = re.search(r"open http://127\.0\.0\.1:(\d+)/\?url=rerun\+http://127\.0\.0\.1:(\d+)/proxy", log)
        assert served, log
        new_web, new_grpc = int(served.group(1)), int(served.group(2))
        assert new_grpc != grpc and new_web == web  # the free one is kept
        for port in (new_grpc, new_web):  # its own server listens where it says
            with socket.create_connection(("127.0.0.1", port), timeout=5):
                pass
        assert procs.stop(p) == 0
