"""Reading testbed MCAP logs, including files cut short by a hard kill.

:func:`read_log` streams the file record by record (it does not need the summary section), so
a file that was never finished still yields every message of every complete chunk; it then
reports ``finished=False``. JSON messages decode to dicts, Foxglove protobuf messages to their
protobuf objects.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

from testbed.errors import LogError


@dataclass(frozen=True)
class LogMessage:
    """One decoded message: ``time_s`` is the log time in simulation seconds."""

    topic: str
    time_s: float
    schema_name: str
    data: Any


@dataclass
class LogContents:
    """Everything in a log, grouped by topic (messages in file order, which is time order)."""

    path: Path
    messages: dict[str, list[LogMessage]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    schemas: dict[str, str] = field(default_factory=dict)
    finished: bool = False
    error: str | None = None

    def topic(self, name: str) -> list[LogMessage]:
        return self.messages.get(name, [])

    @property
    def counts(self) -> dict[str, int]:
        return {t: len(m) for t, m in sorted(self.messages.items())}

    @property
    def time_range_s(self) -> tuple[float, float]:
        times = [m.time_s for msgs in self.messages.values() for m in msgs]
        return (min(times), max(times)) if times else (0.0, 0.0)

    def metadata_json(self, name: str) -> dict[str, Any]:
        """A metadata record whose values were stored as JSON text, decoded."""
        record = self.metadata.get(name, {})
        out: dict[str, Any] = {}
        for k, v in record.items():
            try:
                out[k] = json.loads(v)
            except json.JSONDecodeError:
                out[k] = v
        return out


def _open(path: Path):
    try:
        stream = open(path, "rb")  # noqa: SIM115 - closed by the caller's with-block
    except FileNotFoundError:
        raise LogError(f"log file not found: {path}") from None
    except IsADirectoryError:
        raise LogError(f"not a file: {path}") from None
    except OSError as exc:
        raise LogError(f"cannot read log file {path}: {exc.strerror}") from None
    head = stream.read(8)
    stream.seek(0)
    if head != b"\x89MCAP0\r\n":
        stream.close()
        raise LogError(f"not an MCAP file: {path}")
    return stream


def iter_records(path: str | Path) -> Iterator[tuple[Any, bool]]:
    """Yield ``(record, False)`` for each readable record, then ``(None, True)`` if the file
    ended cleanly or ``(error_text, None)`` if it was cut short or corrupt."""
    path = Path(path)
    with _open(path) as stream:
        reader = StreamReader(stream, validate_crcs=True)
        try:
            for record in reader.records:
                yield record, False
        except (McapError, ValueError, EOFError, OSError) as exc:
            yield f"{type(exc).__name__}: {exc}", None


def read_log(path: str | Path, topics: Iterable[str] | None = None) -> LogContents:
    """Read and decode a log (or the readable prefix of a truncated one).

    Raises:
        LogError: the file is missing, unreadable or not an MCAP file.
    """
    path = Path(path)
    wanted = set(topics) if topics is not None else None
    contents = LogContents(path=path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    decoders: dict[int, Any] = {}
    factory = DecoderFactory()
    for record, status in iter_records(path):
        if status is None:
            contents.error = str(record)
            break
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
            schema = schemas.get(record.schema_id)
            contents.schemas[record.topic] = schema.name if schema else ""
            if record.message_encoding == "json":
                decoders[record.id] = lambda data: json.loads(data)
            else:
                decoders[record.id] = factory.decoder_for(record.message_encoding, schema)
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None or (wanted is not None and channel.topic not in wanted):
                continue
            decoder = decoders.get(record.channel_id)
            data = decoder(record.data) if decoder else record.data
            contents.messages.setdefault(channel.topic, []).append(
                LogMessage(
                    channel.topic, record.log_time / 1e9, contents.schemas[channel.topic], data
                )
            )
        elif isinstance(record, Metadata):
            contents.metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Footer):
            contents.finished = True
    if not contents.finished and contents.error is None:
        contents.error = "file ends before its footer (not finished)"
    return contents


def topic_counts(path: str | Path) -> Counter:
    """Message count per topic, without decoding payloads."""
    counts: Counter = Counter()
    channels: dict[int, str] = {}
    for record, status in iter_records(path):
        if status is None:
            break
        if isinstance(record, Channel):
            channels[record.id] = record.topic
        elif isinstance(record, Message):
            counts[channels.get(record.channel_id, "?")] += 1
    return counts
