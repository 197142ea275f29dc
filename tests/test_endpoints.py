"""Endpoint strings and config values: the one parser the session, the bus and the router share."""

from __future__ import annotations

import pytest

from lmsim_zenoh.runtime.endpoints import endpoint_list, split_endpoint, tcp_address


@pytest.mark.parametrize("ep,split,tcp", [
    ("tcp/10.0.0.5:7447#iface=eth0", ("tcp", "10.0.0.5", 7447), ("10.0.0.5", 7447)),
    ("tls/[::1]:7447?rel=1", ("tls", "::1", 7447), ("::1", 7447)),
    ("ws/localhost:8000", ("ws", "localhost", 8000), ("localhost", 8000)),
    ("udp/127.0.0.1:7447", ("udp", "127.0.0.1", 7447), None),  # not probed with a TCP connect
    ("tcp/host", ("tcp", "host", None), None),
    ("tcp/host:port", ("tcp", "host:port", None), None),
    ("unixsock-stream//tmp/z.sock", ("unixsock-stream", "/tmp/z.sock", None), None),
])
def test_split_endpoint_and_tcp_address(ep, split, tcp):
    assert split_endpoint(ep) == split
    assert tcp_address(ep) == tcp


def test_endpoint_list_flattens_lists_modes_and_locator_groups():
    assert endpoint_list(None) == [] and endpoint_list(3) == [] and endpoint_list("tcp/a:1") == ["tcp/a:1"]
    assert endpoint_list(["tcp/a:1", ["tcp/b:2"], {"locators": ["tcp/c:3"]}, 4]) == ["tcp/a:1", "tcp/b:2", "tcp/c:3"]
    per_mode = {"router": ["tcp/r:1"], "peer": ["tcp/p:2"], "client": []}
    assert endpoint_list(per_mode, "router") == ["tcp/r:1"]
    assert endpoint_list(per_mode, "client") == []
    assert endpoint_list({"peer": ["tcp/p:2"]}, "router") == []  # no entry for this mode
    assert endpoint_list(per_mode) == ["tcp/r:1", "tcp/p:2"]  # no mode: every mode's
    assert endpoint_list({"locators": ["tcp/c:3"]}, "peer") == endpoint_list({"locators": ["tcp/c:3"]}) == ["tcp/c:3"]
