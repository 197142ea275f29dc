"""``lmsim foxglove``: a live bridge to Foxglove on its WebSocket protocol (``foxglove-sdk``, the [foxglove] extra).

Subscribes to sim/truth/landmarks, sim/truth/pose and filter/state/* and serves, on
``ws://HOST:PORT`` (127.0.0.1:8765 unless --host), the channels that ``lmsim record --foxglove`` writes
(:mod:`lmsim_zenoh.tools.foxglove_mcap`: ``foxglove/tf``, ``foxglove/truth/...``,
``foxglove/filters/<f>/...``, in Foxglove's protobuf schemas). Open it in Foxglove with *Open
connection* -> *Foxglove WebSocket* -> ``ws://HOST:PORT``. The true landmarks are sent again every
--relatch seconds, so a client that connects late still gets the map. The per-step inputs come through
ring buffers, so a slow client never slows the simulation.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

from lmsim_zenoh.core.options import UsageError, opt
from lmsim_zenoh.runtime.node import LogicBase, NodeDef, Out, Port
from lmsim_zenoh.wire import protocol as P

EXTRA = "the bridge needs the [foxglove] extra (pip install 'lmsim-zenoh[foxglove]')"


@dataclass(frozen=True)
class FoxgloveOptions:
    host: str = opt("127.0.0.1", "address the WebSocket server listens on (0.0.0.0: every interface, for other "
                    "machines; there is no authentication)", metavar="HOST")
    port: int = opt(8765, "WebSocket port (0: any free one, printed)")
    every: int = opt(10, "paths and estimates on the steps that are multiples of K", metavar="K")
    relatch: float = opt(2.0, "seconds between two sends of the true landmarks (for clients that connect late)")

    def check(self) -> None:
        if self.every < 1 or not self.relatch > 0 or not 0 <= self.port <= 65535:
            raise ValueError("--every must be >= 1, --relatch > 0 and --port in 0..65535")


class FoxgloveLogic(LogicBase):
    """Converts each message with :class:`~lmsim_zenoh.tools.foxglove_mcap.FoxgloveScene` and logs it to the
    server's channels (one per topic, created on first use)."""

    def __init__(self, o: FoxgloveOptions) -> None:
        try:
            import foxglove

            from lmsim_zenoh.tools.foxglove_mcap import FoxgloveScene
        except ImportError as e:
            raise UsageError(f"{EXTRA}: {e}") from None
        self.o = o
        self._fg = foxglove
        self.scene = FoxgloveScene(time.time_ns(), every=o.every)
        self.server: Any = None
        self.channels: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        self._landmarks: Any = None
        self._next_relatch = 0.0

    def start(self, ctx, now: float) -> list[Out]:
        super().start(ctx, now)
        try:
            self.server = self._fg.start_server(name="lmsim", host=self.o.host, port=self.o.port)
        except Exception as e:  # the port is taken, the address is not this machine's
            raise UsageError(f"cannot listen on {self.o.host}:{self.o.port}: {e}") from None
        ctx.log.info("Foxglove WebSocket server on ws://%s:%d (%s)", self.o.host, self.server.port,
                     "this machine only; --host 0.0.0.0 for other machines" if self.o.host.startswith("127.")
                     else "reachable from other machines, no authentication")
        return []

    def handle(self, key: str, msg: Any, now: float) -> list[Out]:
        for fm in self.scene.convert(key, msg):
            if fm.topic == "foxglove/truth/landmarks":
                self._landmarks = fm
            self._log(fm)
        return []

    def tick(self, now: float) -> list[Out]:
        if now >= self._next_relatch:
            self._next_relatch = now + self.o.relatch
            if self._landmarks is not None:
                self._log(self._landmarks)
        return []

    def deadline(self) -> float:
        return self._next_relatch

    def _log(self, fm) -> None:
        from lmsim_zenoh.tools.foxglove_mcap import descriptor_set

        ch = self.channels.get(fm.topic)
        if ch is None:
            cls = type(fm.message)
            schema = self._fg.Schema(name=cls.DESCRIPTOR.full_name, encoding="protobuf", data=descriptor_set(cls))
            ch = self.channels[fm.topic] = self._fg.Channel(fm.topic, message_encoding="protobuf", schema=schema)
        ch.log(fm.message.SerializeToString(), log_time=fm.stamp_ns)
        self.counts[fm.topic] = self.counts.get(fm.topic, 0) + 1

    def status(self) -> str:
        return f"sent {sum(self.counts.values())} messages on {len(self.counts)} channels"

    def close(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None


NODE = NodeDef(
    command="foxglove", summary="live bridge to Foxglove (WebSocket protocol, Foxglove's schemas)",
    options=FoxgloveOptions,
    inputs=lambda o: (Port(P.TRUTH_LANDMARKS), *(Port(k, observe=True) for k in (P.TRUTH_POSE,
                                                                                 f"{P.FILTER_STATE}/*"))),
    outputs=lambda o: (),
    make=FoxgloveLogic)
