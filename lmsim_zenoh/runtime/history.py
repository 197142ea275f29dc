"""The long history of a per-step key, on disk: what a late or restarted filter replays.

A publisher of a key with full history (``sim/meas``, ``sim/truth/pose``) keeps only its last few
thousand samples in Zenoh's in-memory cache (sample-miss recovery for short outages) and appends
every payload here as well; a queryable serves step ranges from it (``history/<key>``, see
:mod:`lmsim_zenoh.runtime.bus`). So the history can hold the default 100,000 steps while the process's memory
stays flat.

Storage: segments of ``size`` steps, each an index file of fixed records (step, offset, length) and a
data file of the payloads, both anonymous temporary files (unlinked at creation: nothing is left on
disk when the process ends, even on ``kill -9``). Two segments are kept, so at least the last
``size`` steps are always served and the disk use is bounded by about ``2 × size`` payloads.

Any node's per-step output can have one (``Port.store``, :func:`lmsim_zenoh.wire.protocol.stored`): the
sim's ``sim/meas`` and ``sim/truth/pose``, every filter's ``filter/state/<name>`` and ``filter/smoothed/<name>``.
"""

from __future__ import annotations

import os
import struct
import tempfile
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import IO

_REC = struct.Struct("<qqI")  # step, offset in the data file, payload length


@dataclass
class _Segment:
    first: int  # the step of record 0
    index: IO[bytes] = field(default_factory=lambda: tempfile.TemporaryFile(prefix="lmsim-history-"))
    data: IO[bytes] = field(default_factory=lambda: tempfile.TemporaryFile(prefix="lmsim-history-"))
    count: int = 0
    size: int = 0  # bytes in the data file

    def append(self, step: int, payload: bytes) -> None:
        os.pwrite(self.data.fileno(), payload, self.size)
        os.pwrite(self.index.fileno(), _REC.pack(step, self.size, len(payload)), self.count * _REC.size)
        self.size += len(payload)
        self.count += 1

    def get(self, step: int) -> bytes | None:
        i = step - self.first
        if not 0 <= i < self.count:
            return None
        s, off, n = _REC.unpack(os.pread(self.index.fileno(), _REC.size, i * _REC.size))
        return os.pread(self.data.fileno(), n, off) if s == step else None

    def close(self) -> None:
        self.index.close()
        self.data.close()


class StepHistory:
    """The payloads of one key by step, the last ``size`` steps at least. Steps are appended in
    increasing order (a step at or below the last one is ignored: a restarted sim publishing its
    journal again); a hole (a filter that skipped steps it could not recover) starts a new segment,
    so what came before it is still served while it is among the last ``size`` steps.

    Thread-safe: the publisher appends while the queryable reads.
    """

    def __init__(self, size: int) -> None:
        if size < 1:
            raise ValueError("history size must be >= 1")
        self.size = size
        self._segs: list[_Segment] = []
        self._last: int | None = None
        self._lock = threading.Lock()

    @property
    def last(self) -> int | None:
        return self._last

    @property
    def first(self) -> int | None:
        """The oldest step still served."""
        with self._lock:
            if self._last is None:
                return None
            return max(self._segs[0].first, self._last - self.size + 1)

    def append(self, step: int, payload: bytes) -> None:
        with self._lock:
            if self._last is not None and step <= self._last:
                return
            hole = self._last is not None and step != self._last + 1
            if hole or not self._segs or self._segs[-1].count >= self.size:
                self._segs.append(_Segment(step))
                if len(self._segs) > 2:
                    self._segs.pop(0).close()
            self._segs[-1].append(step, payload)
            self._last = step

    def read(self, lo: int, hi: int, max_bytes: int = 8 << 20,
             max_count: int | None = None) -> list[tuple[int, bytes]]:
        """The kept payloads of steps ``lo``..``hi`` (inclusive), in step order: the first ``max_count`` of them,
        up to ``max_bytes``."""
        return self.answer(lo, hi, max_bytes, max_count)[0]

    def answer(self, lo: int, hi: int, max_bytes: int = 8 << 20,
               max_count: int | None = None) -> tuple[list[tuple[int, bytes]], list[tuple[int, int]]]:
        """What :meth:`read` returns, and the ranges of steps among those it answers for that this history
        will never serve (older than it keeps, or a hole): all of ``lo``..``hi`` up to its newest step, or up
        to the last step returned when a limit cut the answer short. Steps after the newest one are not
        among them: those may still come. One lock, so a step appended meanwhile is in neither or in both."""
        out: list[tuple[int, bytes]] = []
        total = 0
        full = False
        with self._lock:
            if self._last is None:
                return out, []
            oldest = self._last - self.size + 1
            for seg, step in self._steps(max(lo, oldest, 1), min(hi, self._last)):
                p = seg.get(step)
                if p is None:
                    continue
                total += len(p)
                if out and (total > max_bytes or len(out) == max_count):
                    full = True
                    break
                out.append((step, p))
            end = out[-1][0] if full else min(hi, self._last)
        return out, _holes(lo, end, [s for s, _ in out])

    def _steps(self, lo: int, hi: int) -> Iterator[tuple[_Segment, int]]:
        """(segment, step) for the steps lo..hi the segments hold, in order (over a hole at once)."""
        for seg in self._segs:
            for step in range(max(lo, seg.first), min(hi, seg.first + seg.count - 1) + 1):
                yield seg, step

    def _drop_all(self) -> None:
        for seg in self._segs:
            seg.close()
        self._segs.clear()

    def close(self) -> None:
        with self._lock:
            self._drop_all()
            self._last = None


def _holes(lo: int, end: int, steps: list[int]) -> list[tuple[int, int]]:
    """The ranges of lo..end not among ``steps`` (sorted)."""
    out: list[tuple[int, int]] = []
    nxt = lo
    for step in steps + [end + 1]:
        if step > nxt and nxt <= end:
            out.append((nxt, min(step - 1, end)))
        nxt = max(nxt, step + 1)
    return out
