"""MCAP recordings of the bus (``lmsim record``, ``lmsim demo --mcap``, ``lmsim replay``). No Zenoh here.

One recorded key gives two channels that share the key's JSON Schema (schema encoding
``jsonschema``, the file in ``schemas/``):

* topic ``KEY`` (e.g. ``sim/meas``), message encoding ``json``: the payload as JSON per that schema
  (msgpack ``bin`` fields as base64 strings, as the schemas say), which Foxglove and the ``mcap`` CLI
  decode;
* topic ``msgpack/KEY``, message encoding ``msgpack``: the payload's original bytes, which
  ``lmsim replay`` publishes again, so that a replay is bit-identical to the live run.

A key outside the protocol (no schema) is kept as its ``msgpack/KEY`` channel only. With ``foxglove=True``
the writer also draws the run in Foxglove's well-known schemas (``foxglove/...`` channels, protobuf:
:mod:`lmsim_zenoh.tools.foxglove_mcap`), which readers of the key channels ignore. Log time is the
receive time (ns since the Unix epoch), publish time the sim time (``t``, or the newest ``t`` seen for
a payload without one). Chunks are small and flushed every ``flush_s``, so a recorder killed with
``kill -9`` leaves a file that :func:`read_messages` reads up to the last flushed chunk.
"""

from __future__ import annotations

import base64
import io
import json
import logging
import queue
import struct
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import msgpack
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from lmsim_zenoh import __version__
from lmsim_zenoh.core.config import PROJECT_ROOT
from lmsim_zenoh.wire import protocol as P

SCHEMA_DIR = PROJECT_ROOT / "schemas"
SCHEMA_ENCODING = "jsonschema"
JSON, MSGPACK, PROTOBUF = "json", "msgpack", "protobuf"
RAW_PREFIX = "msgpack/"  # topic prefix of the channels holding the original bytes
CHUNK_SIZE = 256 * 1024  # uncompressed bytes per chunk (about 50 steps of the default demo)
FLUSH_S = 0.5
MAGIC = b"\x89MCAP0\r\n"  # the 8 bytes every MCAP file starts with
QUEUE_MAX = 100_000  # payloads submitted but not yet written; a full queue holds up the subscriber (lossless)
COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
log = logging.getLogger("lmsim.mcap")

# What a reader takes from a recording, which is untrusted input (docs/recording.md): a chunk's stated and
# actual uncompressed size, a message's size and a file's channel count are capped, so a small file cannot
# make the reader allocate gigabytes or keep tens of thousands of channels.
MAX_CHUNK_BYTES = 64 << 20  # uncompressed bytes of one chunk (the writer's are 256 KiB)
MAX_MESSAGE_BYTES = 16 << 20  # bytes of one message (a payload of this package is at most a few MB)
MAX_RECORD_BYTES = MAX_CHUNK_BYTES + (1 << 20)  # bytes of one record as stored (a compressed chunk)
MAX_CHANNELS = 1024  # channels of one file (two per key: 512 keys; the recorder keeps fewer)
MAX_OTHER_KEYS = 100  # filter keys, and foreign keys, a recorder records besides the protocol's fixed ones


class RecordingError(Exception):
    """A file that is not a readable MCAP recording; ``str(e)`` says why."""


class Unreadable(Exception):
    """A record past which the file is not read (too large, too many channels, malformed); ``str(e)`` says why."""


def _mib(n: int) -> str:
    return f"{n / (1 << 20):,.0f} MiB" if n >= 1 << 20 else f"{n:,} bytes"


LISTED_KEYS = 20  # keys a status line names at most (the others are counted)


def key_counts(counts: Mapping[str, int], limit: int = LISTED_KEYS) -> str:
    """``key n, key n, ...`` for a log line: the keys were on the bus (or in a recording of it), so each is
    printed escaped and bounded, and at most ``limit`` of them."""
    items = sorted(counts.items())
    more = f", and {len(items) - limit} more keys" if len(items) > limit else ""
    return ", ".join(f"{P.printable(k)} {n}" for k, n in items[:limit]) + more


def schema_text(rel_key: str) -> bytes:
    """The JSON Schema file of a protocol key, as stored in the channel's schema record."""
    return (SCHEMA_DIR / P.key_spec(rel_key).schema).read_bytes()


def _b64(x: Any) -> str:
    if isinstance(x, bytes):
        return base64.b64encode(x).decode("ascii")
    raise TypeError(f"{type(x).__name__} is not JSON serializable")


def to_json(payload: bytes) -> bytes:
    """A msgpack payload as the JSON its key's schema describes (bin fields as base64 strings, as
    :func:`~lmsim_zenoh.wire.protocol.to_json_compatible` gives; here by the C encoder's ``default`` hook,
    about 2.5x faster than walking every list in Python)."""
    d = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    return json.dumps(d, separators=(",", ":"), allow_nan=False, default=_b64).encode()


def from_json(data: bytes, schema: dict[str, Any] | None) -> bytes:
    """The msgpack payload of a JSON message: fields the schema marks ``contentEncoding: base64`` become
    bin again. For payloads of this package's encoder it gives back the original bytes (floats are
    float64 on both sides); replay uses it only for recordings made without the msgpack channels."""
    d = json.loads(data)
    props = (schema or {}).get("properties", {})
    if isinstance(d, dict):
        d = {k: base64.b64decode(v) if isinstance(v, str) and props.get(k, {}).get("contentEncoding") == "base64"
             else v for k, v in d.items()}
    return msgpack.packb(d, use_bin_type=True)


def sim_time(msg: Any) -> float | None:
    t = getattr(msg, "t", None)
    return float(t) if t is not None else None


@dataclass
class _Channels:
    json: int | None
    raw: int | None


class McapWriter:
    """Writes payloads of relative keys to an MCAP file; thread-safe. ``write`` decodes a protocol
    payload with its key's codec and raises :class:`~lmsim_zenoh.wire.protocol.DecodeError` for a malformed
    one, so only valid payloads are kept. ``submit`` hands a payload to the writer's own thread and
    returns at once (a Zenoh callback, in the router's process for ``lmsim demo``, must not hold up the
    delivery of other samples); a malformed one goes to ``on_reject(key, reason)``.
    """

    def __init__(self, path: str | Path, *, namespace: str = "", chunk_size: int = CHUNK_SIZE,
                 compression: str = "zstd", keep_msgpack: bool = True, flush_s: float | None = FLUSH_S,
                 metadata: dict[str, str] | None = None, foxglove: bool = False) -> None:
        started_ns = time.time_ns()
        # Foxglove's schemas first: without the [foxglove] extra this raises ImportError before a file exists.
        self._fox = None
        if foxglove:
            from lmsim_zenoh.tools.foxglove_mcap import FoxgloveScene

            self._fox = FoxgloveScene(started_ns)
        self._fox_channels: dict[str, int] = {}
        self.fox_counts: Counter[str] = Counter()
        self.path = Path(path)
        self._fh: IO[bytes] = open(self.path, "wb")
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=COMPRESSION[compression])
        self._w.start(profile="", library=f"lmsim-zenoh {__version__}")
        self._w.add_metadata("lmsim", {"namespace": namespace, "version": __version__,
                                       "started_ns": str(started_ns), **(metadata or {})})
        self._fh.flush()  # a valid (empty) recording from the start: readers never see a file without its magic
        self._keep_msgpack = keep_msgpack
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, _Channels] = {}
        self._seq: Counter[int] = Counter()
        self._sim_ns = 0
        self.counts: Counter[str] = Counter()
        self.top_step: dict[str, int] = {}
        self.steps: dict[str, set[int]] = {}  # the steps recorded per key (what a catch-up still lacks)
        self.t_top: dict[str, float] = {}  # when each key's newest step was recorded (monotonic)
        self.max_other_keys = MAX_OTHER_KEYS
        self.left_out: Counter[str] = Counter()  # payloads not recorded because the key bound was reached
        self._others: Counter[str] = Counter()
        self._admitted: set[str] = set()
        self.closed = False
        self.on_reject: Callable[[str, str], None] | None = None
        self._queue: queue.Queue[tuple[str, bytes, int] | None] = queue.Queue(maxsize=QUEUE_MAX)
        self._worker: threading.Thread | None = None
        self._closing = False
        self._stop = threading.Event()
        self._flusher: threading.Thread | None = None
        if flush_s:
            self._flusher = threading.Thread(target=self._flush_loop, args=(flush_s,), name="mcap-flush", daemon=True)
            self._flusher.start()

    # -- channels
    def _schema_id(self, rel_key: str) -> int:
        spec = P.key_spec(rel_key)
        if spec.key not in self._schemas:
            self._schemas[spec.key] = self._w.register_schema(
                name=f"lmsim.{Path(spec.schema).stem}", encoding=SCHEMA_ENCODING, data=schema_text(rel_key))
        return self._schemas[spec.key]

    def _channels_for(self, rel_key: str, known: bool) -> _Channels:
        ch = self._channels.get(rel_key)
        if ch is None:
            if known:
                spec = P.key_spec(rel_key)
                meta = {"key": rel_key, "latched": str(spec.latched).lower(), "history": spec.history}
                sid = self._schema_id(rel_key)
                ch = _Channels(self._w.register_channel(rel_key, JSON, sid, meta),
                               self._w.register_channel(RAW_PREFIX + rel_key, MSGPACK, sid, meta)
                               if self._keep_msgpack else None)
            else:  # no schema: the bytes only
                ch = _Channels(None, self._w.register_channel(RAW_PREFIX + rel_key, MSGPACK, 0, {"key": rel_key}))
            self._channels[rel_key] = ch
        return ch

    # -- writing
    def _admit(self, rel_key: str) -> bool:
        """Whether the key is recorded: the protocol's fixed keys always; a filter's key (``filter/state/<name>``)
        while fewer than ``max_other_keys`` are, and so a foreign key, each kind on its own budget, so a flood
        of foreign keys never crowds out a filter. Warns once, for the first key left out; then counts."""
        if rel_key in P.KEYS:
            return True
        with self._lock:
            if rel_key in self._admitted:
                return True
            kind = "filter" if any(rel_key.startswith(k + "/") and P.valid_name(rel_key[len(k) + 1:])
                                   for k in P.PER_FILTER) else "other"
            if self._others[kind] < self.max_other_keys:
                self._others[kind] += 1
                self._admitted.add(rel_key)
                return True
            if not self.left_out:
                log.warning("%s: recording at most %d %s keys: leaving out %s and every further new one "
                            "(counted)", self.path, self.max_other_keys, "filter" if kind == "filter" else
                            "foreign", P.printable(rel_key))
            self.left_out[rel_key if len(self.left_out) < MAX_CHANNELS else "..."] += 1
            return False

    def write(self, rel_key: str, payload: bytes, msg: Any = None, recv_ns: int | None = None) -> bool:
        """Record one payload (``msg``: its decoded message when the caller has it). False once closed,
        or when the key is left out (:meth:`_admit`)."""
        if not self._admit(rel_key):
            return False
        try:
            P.key_spec(rel_key)
            known = True
        except KeyError:
            known = False
        if known and msg is None:
            msg = P.decode(rel_key, payload)
        data = to_json(payload) if known else b""
        t = sim_time(msg)
        step = getattr(msg, "step", None)
        with self._lock:
            if self.closed:
                return False
            now = recv_ns if recv_ns is not None else time.time_ns()
            if t is not None:
                self._sim_ns = max(self._sim_ns, round(t * 1e9))
            pub = round(t * 1e9) if t is not None else self._sim_ns
            ch = self._channels_for(rel_key, known)
            for cid, body in ((ch.json, data), (ch.raw, payload)):
                if cid is not None:
                    self._w.add_message(cid, log_time=now, data=body, publish_time=pub, sequence=self._seq[cid])
                    self._seq[cid] += 1
            self.counts[rel_key] += 1
            if self._fox is not None and known:
                self._write_foxglove(rel_key, msg, pub)
            if isinstance(step, int):
                self._note_step(rel_key, step)
        return True

    def _note_step(self, rel_key: str, step: int) -> None:
        """The steps recorded per key (under the lock): what a catch-up asks for, and the newest's arrival."""
        if step > self.top_step.get(rel_key, -1):
            self.top_step[rel_key] = step
            self.t_top[rel_key] = time.monotonic()
        self.steps.setdefault(rel_key, set()).add(step)

    def _write_foxglove(self, rel_key: str, msg: Any, pub: int) -> None:
        """The Foxglove messages of one payload (under the lock); log time = their timestamp, the step's time."""
        for fm in self._fox.convert(rel_key, msg):
            cid = self._fox_channels.get(fm.topic)
            if cid is None:
                cid = self._fox_channels[fm.topic] = self._foxglove_channel(fm.topic, rel_key, fm.message)
            self._w.add_message(cid, log_time=fm.stamp_ns, data=fm.message.SerializeToString(), publish_time=pub,
                                sequence=self._seq[cid])
            self._seq[cid] += 1
            self.fox_counts[fm.topic] += 1

    def _foxglove_channel(self, topic: str, rel_key: str, message: Any) -> int:
        from lmsim_zenoh.tools.foxglove_mcap import descriptor_set

        name = message.DESCRIPTOR.full_name
        if name not in self._schemas:
            self._schemas[name] = self._w.register_schema(name=name, encoding=PROTOBUF,
                                                          data=descriptor_set(type(message)))
        return self._w.register_channel(topic, PROTOBUF, self._schemas[name], {"from": rel_key})

    def left_out_status(self) -> str:
        """"" or what the key bound left out, for the recorder's last line."""
        if not self.left_out:
            return ""
        keys = len(self.left_out) if "..." not in self.left_out else f"more than {MAX_CHANNELS}"
        return f"left out {self.left_out.total()} payloads on {keys} keys past the bound of {self.max_other_keys}"

    def written(self) -> int:
        """How many payloads are in the file so far."""
        with self._lock:
            return self.counts.total()

    def submit(self, rel_key: str, payload: bytes) -> None:
        """Record a payload received now, on the writer's thread (blocks only when QUEUE_MAX wait)."""
        if self._closing:
            return
        if self._worker is None:
            with self._lock:
                if self._worker is None:
                    self._worker = threading.Thread(target=self._work, name="mcap-write", daemon=True)
                    self._worker.start()
        self._queue.put((rel_key, payload, time.time_ns()))

    def _work(self) -> None:
        while (item := self._queue.get()) is not None:
            key, payload, recv_ns = item
            try:
                self.write(key, payload, recv_ns=recv_ns)
            except P.DecodeError as e:
                if self.on_reject is not None:
                    self.on_reject(key, str(e))
            except Exception:  # a full disk must not kill the thread silently
                log.exception("recording %s failed", P.printable(key))
            # Hand the GIL over after each payload: a Zenoh callback waiting for it (the router's, in
            # lmsim demo) gets it within one write instead of the interpreter's 5 ms switch interval.
            time.sleep(0)

    def flush(self) -> None:
        """Write the chunk in progress to the file (what survives a kill -9)."""
        with self._lock:
            if not self.closed:
                self._w.flush()

    def _flush_loop(self, period: float) -> None:
        while not self._stop.wait(period):
            try:
                self.flush()
            except Exception:  # a full disk must not kill the thread silently
                log.exception("flushing %s failed", self.path)

    def close(self) -> None:
        """Finish the file (summary, indexes, footer) once what was submitted is written. Idempotent;
        later writes are ignored."""
        self._closing = True
        if self._worker is not None and self._worker.is_alive():
            self._queue.put(None)
            self._worker.join()
        self._stop.set()
        with self._lock:
            if self.closed:
                return
            self.closed = True
            try:
                self._w.finish()
            finally:
                self._fh.close()
        if self._flusher is not None and self._flusher is not threading.current_thread():
            self._flusher.join(2.0)

    def __enter__(self) -> McapWriter:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# --------------------------------------------------------------------------- reading

@dataclass(frozen=True)
class Recorded:
    """One recorded payload (the original msgpack bytes), in file order."""

    key: str
    payload: bytes
    log_time: int  # ns since the epoch: when the recorder received it
    publish_time: int  # ns of sim time
    latched: bool
    history: str


@dataclass
class Reading:
    """What :func:`read_messages` saw: ``truncated`` when the file ends inside a record (a recorder
    killed before it closed the file), ``error`` the reason the rest could not be read."""

    truncated: bool = False
    error: str = ""
    channels: dict[int, Channel] = field(default_factory=dict)
    schemas: dict[int, Schema] = field(default_factory=dict)


def iter_records(path: str | Path, reading: Reading | None = None) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """Every message of the file in file order, with its channel and schema; reads a file that ends
    early (no summary, a chunk cut short) or holds a record past the caps (``MAX_*``) up to that record
    instead of failing (``reading`` says why it stopped)."""
    reading = reading if reading is not None else Reading()
    try:
        fh = open(path, "rb")
    except OSError as e:
        raise RecordingError(f"{path}: {e.strerror or e}") from None
    with fh:
        if not _starts_as_mcap(fh, path, reading):
            return
        stream = StreamReader(fh, emit_chunks=True, record_size_limit=MAX_RECORD_BYTES).records
        yield from _whole_records(_messages(stream, reading), reading)


def _messages(records: Iterator[Any], reading: Reading) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """The messages of ``records`` (chunks broken up within the caps); Unreadable past a record they exceed."""
    n = 0
    for outer in records:
        for rec in _chunk_records(outer) if isinstance(outer, Chunk) else (outer,):
            if isinstance(rec, Schema):
                reading.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                if rec.id not in reading.channels and len(reading.channels) >= MAX_CHANNELS:
                    raise Unreadable(f"more than {MAX_CHANNELS} channels")
                reading.channels[rec.id] = rec
            elif isinstance(rec, Message):
                n += 1
                ch = reading.channels.get(rec.channel_id)
                if ch is None:
                    raise Unreadable(f"message {n} is on channel {rec.channel_id}, which the file never declared")
                if len(rec.data) > MAX_MESSAGE_BYTES:
                    raise Unreadable(f"message {n} has {_mib(len(rec.data))}, over the limit of "
                                     f"{_mib(MAX_MESSAGE_BYTES)}")
                yield reading.schemas.get(ch.schema_id), ch, rec


def _chunk_records(chunk: Chunk) -> list[Any]:
    """The records of a chunk, decompressed to at most its stated size, itself at most MAX_CHUNK_BYTES."""
    size = chunk.uncompressed_size
    if size > MAX_CHUNK_BYTES:
        raise Unreadable(f"a chunk states {_mib(size)} uncompressed, over the limit of {_mib(MAX_CHUNK_BYTES)}")
    if chunk.compression == "zstd":
        import zstandard

        reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(chunk.data), read_across_frames=True)
        parts, got = [], 0
        while got <= size and (part := reader.read(size + 1 - got)):
            parts.append(part)
            got += len(part)
        data = b"".join(parts)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=size + 1)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise Unreadable(f"a chunk has unknown compression {P.printable(chunk.compression)!r}")
    if len(data) != size:
        raise Unreadable(f"a chunk inflates to {'more' if len(data) > size else 'less'} than its stated "
                         f"{_mib(size)}")
    stream = ReadDataStream(io.BytesIO(data))
    out: list[Any] = []
    while stream.count < size:  # as mcap's breakup_chunk, on the bounded bytes
        opcode, length = stream.read1(), stream.read8()
        if length > size - stream.count:
            raise Unreadable("a record inside a chunk is longer than the chunk")
        read = _IN_CHUNK.get(opcode)
        if read is None:
            stream.read(length)
        else:
            out.append(read(stream, length))
    return out


_IN_CHUNK: dict[int, Callable[[ReadDataStream, int], Any]] = {
    Opcode.CHANNEL: lambda s, n: Channel.read(s), Opcode.SCHEMA: lambda s, n: Schema.read(s),
    Opcode.MESSAGE: lambda s, n: Message.read(s, n)}


def _starts_as_mcap(fh: IO[bytes], path: str | Path, reading: Reading) -> bool:
    """True (at the file's start again) for an MCAP file; False for one cut inside its magic (``reading`` says
    so); RecordingError for anything else."""
    head = fh.read(len(MAGIC))
    if head != MAGIC:
        if MAGIC.startswith(head):  # created but nothing written yet (a recorder starting, or killed then)
            reading.truncated = True
            reading.error = f"the file ends after {len(head)} bytes, inside the MCAP magic"
            return False
        raise RecordingError(f"{path}: not an MCAP file")
    fh.seek(0)
    return True


def _whole_records(records: Iterator[Any], reading: Reading) -> Iterator[Any]:
    """The records up to the first one cut short (the end of a file whose writer was killed: ``reading``
    says why it stopped there)."""
    while True:
        try:
            rec = next(records)
        except StopIteration:
            return
        except Unreadable as e:
            reading.truncated = True
            reading.error = str(e)
            return
        except (EOFError, struct.error, EndOfFile):  # the end of a file whose writer was killed
            reading.truncated = True
            reading.error = "the file ends inside a record (cut short)"
            return
        except Exception as e:  # junk: a record that is not what its opcode says
            reading.truncated = True
            reading.error = P.printable(f"a malformed record ({type(e).__name__}: {e})")
            return
        yield rec


def read_messages(path: str | Path, reading: Reading | None = None) -> Iterator[Recorded]:
    """The recorded payloads as they were on the wire, in file order: the ``msgpack/KEY`` channels, or,
    for a key recorded without them, its JSON re-encoded (:func:`from_json`). A protocol key is latched
    and has the history the protocol says, whatever its channel claims. A JSON message that is not JSON
    ends the reading there (``reading`` says so); a schema that is not JSON counts as none."""
    reading = reading if reading is not None else Reading()
    schemas: dict[int, dict] = {}
    has_raw: dict[str, bool] = {}  # key -> a msgpack channel holds its bytes (registered with the JSON one)
    for schema, ch, m in iter_records(path, reading):
        key = _key_of(ch)
        latched, history = _qos(key, ch)
        if ch.message_encoding == MSGPACK:
            yield Recorded(key, m.data, m.log_time, m.publish_time, latched, history)
            continue
        if key not in has_raw:
            has_raw[key] = any(c.message_encoding == MSGPACK and _key_of(c) == key for c in reading.channels.values())
        if ch.message_encoding == JSON and not has_raw[key]:
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = _schema_json(schema)
            try:
                payload = from_json(m.data, schemas.get(schema.id) if schema else None)
            except (ValueError, TypeError, AttributeError, OverflowError, msgpack.PackException):
                reading.truncated = True
                reading.error = f"a JSON message on {P.printable(key)} is not valid JSON"
                return
            yield Recorded(key, payload, m.log_time, m.publish_time, latched, history)


def _qos(key: str, ch: Channel) -> tuple[bool, str]:
    """(latched, history) of a recorded key: the protocol's for its keys, else the channel's if it is one."""
    try:
        spec = P.key_spec(key)
    except KeyError:
        history = ch.metadata.get("history", "")
        return ch.metadata.get("latched") == "true", history if history in ("", "full", "last") else ""
    return spec.latched, spec.history


def _schema_json(schema: Schema) -> dict:
    if schema.encoding != SCHEMA_ENCODING:
        return {}
    try:
        d = json.loads(schema.data)
    except ValueError:
        return {}
    return d if isinstance(d, dict) and isinstance(d.get("properties", {}), dict) else {}


def _key_of(ch: Channel) -> str:
    return ch.metadata.get("key") or ch.topic.removeprefix(RAW_PREFIX)


@dataclass(frozen=True)
class Summary:
    """Channels (topic, message encoding, schema name, messages) and totals of a recording."""

    channels: tuple[tuple[str, str, str, int], ...]
    messages: int
    chunks: int
    start_ns: int
    end_ns: int
    from_index: bool  # True: the file's summary section; False: counted by reading (a file cut short)


def summarize(path: str | Path) -> Summary:
    """The ``mcap`` package's summary of a finished file; for one cut short, the same figures counted
    by reading it through."""
    with open(path, "rb") as fh:
        try:
            s = make_reader(fh).get_summary()
        except (McapError, ValueError, EOFError, OSError, struct.error):  # struct.error: a file cut short
            s = None
        if s is not None and s.statistics is not None:
            st = s.statistics
            rows = tuple((c.topic, c.message_encoding, s.schemas[c.schema_id].name if c.schema_id else "",
                          st.channel_message_counts.get(cid, 0)) for cid, c in sorted(s.channels.items()))
            return Summary(rows, st.message_count, st.chunk_count, st.message_start_time, st.message_end_time, True)
    counts: Counter[int] = Counter()
    reading = Reading()
    t0 = t1 = 0
    for _, ch, m in iter_records(path, reading):
        counts[ch.id] += 1
        t0 = min(t0, m.log_time) if t0 else m.log_time
        t1 = max(t1, m.log_time)
    rows = tuple((c.topic, c.message_encoding, reading.schemas[c.schema_id].name if c.schema_id in reading.schemas
                  else "", counts[cid]) for cid, c in sorted(reading.channels.items()))
    return Summary(rows, sum(counts.values()), 0, t0, t1, False)
