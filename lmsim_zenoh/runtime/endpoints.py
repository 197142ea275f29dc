"""Zenoh endpoint strings, parsed in one place (session opening, the bus's config and reach checks, the router).

An endpoint is ``PROTO/ADDRESS[?metadata][#config]``, e.g. ``tcp/10.0.0.5:7447#iface=eth0`` or
``tls/[::1]:7447``. A config's ``connect/endpoints`` or ``listen/endpoints`` is a list of them, a map from
mode to such a list, or holds locator groups (``{"locators": [...]}``).
"""

from __future__ import annotations

import re
from typing import Any

TCP_PROTOS = ("tcp", "tls", "ws")  # endpoints whose address a plain TCP connect can probe


def split_endpoint(ep: str) -> tuple[str, str, int | None]:
    """``tcp/10.0.0.5:7447#iface=eth0`` -> ``("tcp", "10.0.0.5", 7447)``; ``[::1]`` -> ``"::1"``."""
    proto, _, addr = ep.partition("/")
    addr = re.split(r"[#?]", addr, maxsplit=1)[0]
    host, sep, port = addr.rpartition(":")
    if not sep or not port.isdigit():
        return proto, addr.strip("[]"), None
    return proto, host.strip("[]"), int(port)


def tcp_address(ep: str) -> tuple[str, int] | None:
    """``(host, port)`` of an endpoint a TCP connect can probe (:data:`TCP_PROTOS` with a port), else None."""
    proto, host, port = split_endpoint(ep)
    return (host, port) if proto in TCP_PROTOS and port is not None else None


def endpoint_list(value: Any, mode: str | None = None) -> list[str]:
    """The endpoint strings of a config value: a list (nested lists and locator groups flattened), or a map
    per mode (``mode``'s entry; every mode's when ``mode`` is None). Anything else gives none."""
    if isinstance(value, dict):
        if mode is not None and mode in value:
            value = value[mode]
        elif mode is None and "locators" not in value:
            value = list(value.values())
    out: list[str] = []

    def walk(v: Any) -> None:
        if isinstance(v, str):
            out.append(v)
        elif isinstance(v, list):
            for x in v:
                walk(x)
        elif isinstance(v, dict):
            walk(v.get("locators", []))

    walk(value)
    return out
