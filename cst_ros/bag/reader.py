"""Read ROS 2 MCAP bags, say what is wrong with bad ones, and repair truncated ones.

* :func:`bag_info` -- what ``ros2 bag info`` shows, as a dict (from the MCAP summary).
* :func:`iter_raw` -- the raw CDR messages in log-time order.
* :func:`scan` -- ``mcap``'s ``StreamReader`` over a file that may be truncated: what the
  complete chunks hold and why it stopped.
* :func:`recover` -- rewrite a truncated file (recorder killed, disk full) into a valid bag
  with every message of its complete chunks.

Every failure is a :class:`BagError` whose message says in words what is wrong with the
file (empty, not MCAP, another profile, truncated and how much is recoverable).
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import yaml
import zstandard
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from .writer import BagError, BagWriter

__all__ = [
    "BagError",
    "RawMessage",
    "SERVICE_EVENT_SUFFIX",
    "ScanResult",
    "TruncatedBagError",
    "bag_info",
    "iter_raw",
    "recover",
    "scan",
]

_MAGIC = b"\x89MCAP0\r\n"
# What a torn or corrupt record raises in mcap: CRC mismatches are ValueErrors, zstd raises
# ZstdError, lz4 RuntimeError, short reads EndOfFile (McapError) or struct.error.
_DECODE_ERRORS = (McapError, ValueError, struct.error, zlib.error, zstandard.ZstdError)
_DECODE_ERRORS += (RuntimeError, EOFError)
#: rosidl/rclpy: service introspection events are published on ``<service>`` + this
SERVICE_EVENT_SUFFIX = "/_service_event"
PathLike = str | os.PathLike


class RawMessage(NamedTuple):
    """One recorded message, still CDR encoded."""

    topic: str
    type_name: str
    data: bytes
    log_time: int
    publish_time: int
    sequence: int


@dataclass
class ScanResult:
    """What a linear scan of an MCAP file found.

    ``complete``: footer and closing magic found; ``chunks`` / ``messages``: complete chunks
    and the messages in them; ``valid_until``: offset after the last complete record of the
    data section; ``stop_reason``: why the scan stopped before a footer.
    """

    size: int
    header: Header | None = None
    complete: bool = False
    chunks: int = 0
    messages: int = 0
    valid_until: int = len(_MAGIC)
    stop_reason: str = ""
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    channel_counts: dict[int, int] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None
    skipped: list = field(default_factory=list)  # (offset, bytes, reason) of skipped chunks


class TruncatedBagError(BagError):
    """The file has no footer (the writer died); ``scan`` (a :class:`ScanResult`) says what
    survived."""

    def __init__(self, message: str, scan_result: ScanResult):
        super().__init__(message)
        self.scan = scan_result


def _check_file(path: Path) -> int:
    """Return the size of ``path`` or raise BagError if it cannot be an MCAP file."""
    if not path.exists():
        raise BagError(f"{path}: no such file")
    if path.is_dir():
        raise BagError(f"{path} is a directory; give the .mcap file inside it")
    size = path.stat().st_size
    if size == 0:
        raise BagError(f"{path} is empty (0 bytes): the recorder wrote nothing, nothing to read")
    with open(path, "rb") as handle:
        start = handle.read(len(_MAGIC))
    if start != _MAGIC:
        if _MAGIC.startswith(start):
            raise BagError(
                f"{path} is truncated inside the MCAP magic ({size} bytes): nothing to recover"
            )
        raise BagError(f"{path} is not an MCAP file (it starts with {start!r}, not {_MAGIC!r})")
    return size


def _check_profile(path: Path, header: Header) -> None:
    if header.profile != "ros2":
        shown = f"profile {header.profile!r}" if header.profile else "no profile"
        raise BagError(
            f"{path} is an MCAP file with {shown} (written by {header.library or 'unknown'}), "
            "not a ROS 2 bag (profile 'ros2'); it cannot be read or played as one"
        )


def _stop_reason(handle: Any, offset: int, size: int, err: Exception) -> str:
    # Only to word the message: the opcode and length of the record that failed.
    handle.seek(offset)
    head = handle.read(9)
    if len(head) < 9:
        return (
            "the file ends without a footer"
            if not head
            else f"the file ends inside a record header at byte {offset}"
        )
    opcode, length = struct.unpack("<BQ", head)
    if offset + 9 + length > size:
        name = next((o.name for o in Opcode if o == opcode), opcode)
        present = size - offset - 9
        return f"the last {name} record at byte {offset} is cut off ({present} of {length} bytes)"
    return f"the record at byte {offset} is corrupt ({type(err).__name__}: {err})"


def _records(path: Path, result: ScanResult, skip_corrupt: bool = False) -> Iterator[Any]:
    """Yield the data-section records of ``path`` (chunks expanded) while filling ``result``;
    ``skip_corrupt``: a chunk that was read whole but does not decompress or fails its CRC
    is passed over (noted in ``result.skipped``), not the end of the scan."""
    with open(path, "rb") as handle:
        records = StreamReader(handle, emit_chunks=True, validate_crcs=True).records
        offset, data_section = len(_MAGIC), True
        while True:
            whole = False  # the record was read to its end (its framing is intact)
            try:
                record = next(records)
                whole = True
                # a torn chunk fails here (decompression or CRC) and is not counted
                items = (
                    breakup_chunk(record, validate_crc=True)
                    if isinstance(record, Chunk)
                    else [record]
                )
            except StopIteration:
                break
            except _DECODE_ERRORS as err:
                if skip_corrupt and whole and isinstance(record, Chunk) and data_section:
                    # MCAP chunks are independent: only this one's content is damaged
                    end = handle.tell()
                    result.skipped.append((offset, end - offset, f"{type(err).__name__}: {err}"))
                    offset = end
                    continue
                if result.complete:
                    result.complete = False
                    result.stop_reason = "the footer is not followed by the closing magic"
                    return
                if result.header is None:
                    raise BagError(
                        f"{path} is truncated before its MCAP Header record: nothing to recover"
                    ) from None
                result.stop_reason = _stop_reason(handle, offset, result.size, err)
                return
            offset = handle.tell()
            if result.header is None and not isinstance(record, Header):
                raise BagError(f"{path} does not start with an MCAP Header record")
            if isinstance(record, Header):
                _check_profile(path, record)
                result.header = record
            elif isinstance(record, Footer):
                result.complete = True
            elif isinstance(record, DataEnd):
                data_section, result.valid_until = False, offset
            elif data_section:
                result.valid_until = offset
                result.chunks += isinstance(record, Chunk)
                for item in items:
                    if isinstance(item, Schema):
                        result.schemas[item.id] = item
                    elif isinstance(item, Channel):
                        result.channels[item.id] = item
                    elif isinstance(item, Message):
                        result.messages += 1
                        counts = result.channel_counts
                        counts[item.channel_id] = counts.get(item.channel_id, 0) + 1
                        t, first, last = item.log_time, result.start_ns, result.end_ns
                        result.start_ns = t if first is None else min(first, t)
                        result.end_ns = t if last is None else max(last, t)
                    yield item


def scan(
    path: PathLike,
    on_record: Callable[[Any], None] | None = None,
    skip_corrupt: bool = False,
) -> ScanResult:
    """Read an MCAP file record by record up to its first incomplete or corrupt record
    (``skip_corrupt``: a corrupt but whole chunk is passed over, ``result.skipped``).

    ``on_record`` is called with every Schema, Channel, Message and Metadata record of the
    data section, in file order. Raises :class:`BagError` for files that are empty, not
    MCAP or not ROS 2 bags.
    """
    path = Path(path)
    result = ScanResult(size=_check_file(path))
    for record in _records(path, result, skip_corrupt):
        if on_record is not None:
            on_record(record)
    return result


def _truncated(path: Path) -> TruncatedBagError | BagError:
    result = scan(path)
    if result.complete:  # a footer exists, but bytes follow the closing magic
        return BagError(
            f"{path} has data after its MCAP footer; rewrite it with `cst-ros bag recover`"
        )
    return TruncatedBagError(
        f"{path} is truncated: {result.stop_reason} (the recorder was probably killed before "
        f"it could finish the file). {result.chunks} complete chunk(s) with {result.messages} "
        f"message(s) on {len(result.channel_counts)} topic(s) can be recovered; the last "
        f"{result.size - result.valid_until} byte(s) are lost. Repair it with "
        f"`cst-ros bag recover {path} <new.mcap>`.",
        result,
    )


def _open_complete(path: Path) -> tuple[int, SeekingReader, Any, Any]:
    """Return (size, reader, summary, open handle) of a finished bag, else raise."""
    size = _check_file(path)
    with open(path, "rb") as handle:
        handle.seek(max(0, size - len(_MAGIC)))
        finished = size > 2 * len(_MAGIC) and handle.read() == _MAGIC
    if not finished:
        raise _truncated(path)
    handle = open(path, "rb")
    try:
        reader = SeekingReader(handle, validate_crcs=True)
        _check_profile(path, reader.get_header())
        return size, reader, reader.get_summary(), handle
    except BagError:
        handle.close()
        raise
    except _DECODE_ERRORS as err:
        handle.close()
        raise BagError(
            f"{path} has an unreadable MCAP summary ({err}); try `cst-ros bag recover`"
        ) from None


def _yaml(text: str) -> Any:
    try:
        return yaml.safe_load(text) if text else None
    except yaml.YAMLError:
        return None


def bag_info(path: PathLike) -> dict[str, Any]:
    """Describe a bag like ``ros2 bag info`` does.

    Returns
    -------
    dict
        ``path``, ``size`` (bytes), ``storage_identifier``, ``profile``, ``library``,
        ``message_count``, ``start_ns``, ``end_ns``, ``duration_ns``, ``duration_s``,
        ``chunk_count``, ``compression`` (list), ``topics`` (dicts ``name``, ``type``,
        ``count``, ``serialization_format``, ``offered_qos_profiles``, ``type_hash``,
        ``schema_encoding``; by name), ``types``, ``services`` (recorded through
        ``/_service_event`` topics), ``metadata`` (MCAP Metadata records by name),
        ``rosbag2_metadata`` (parsed ``serialized_metadata`` or None), ``ros_distro``.

    Raises
    ------
    BagError
        Missing, empty, non-MCAP or non-ROS 2 file; :class:`TruncatedBagError` for a file
        without footer, saying what can be recovered.
    """
    path = Path(path)
    size, reader, summary, handle = _open_complete(path)
    with handle:
        try:
            header = reader.get_header()
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        except _DECODE_ERRORS as err:
            raise BagError(f"{path}: a metadata record is unreadable ({err})") from None
    if summary is None or summary.statistics is None:  # another writer: count by scanning
        found = scan(path)
        schemas, channels, counts = found.schemas, found.channels, found.channel_counts
        count, start, end, chunks = found.messages, found.start_ns, found.end_ns, found.chunks
        compression: list[str] = []
    else:
        stats = summary.statistics
        schemas, channels, counts = summary.schemas, summary.channels, stats.channel_message_counts
        count, chunks = stats.message_count, stats.chunk_count
        start, end = (stats.message_start_time, stats.message_end_time) if count else (None, None)
        compression = sorted({c.compression or "none" for c in summary.chunk_indexes})
    topics = []
    for channel in channels.values():
        schema = schemas.get(channel.schema_id)
        qos = _yaml(channel.metadata.get("offered_qos_profiles", ""))
        topics.append(
            {
                "name": channel.topic,
                "type": schema.name if schema else "",
                "count": counts.get(channel.id, 0),
                "serialization_format": channel.message_encoding,
                "offered_qos_profiles": qos if isinstance(qos, list) else [],
                "type_hash": channel.metadata.get("topic_type_hash", ""),
                "schema_encoding": schema.encoding if schema else "",
            }
        )
    topics.sort(key=lambda t: t["name"])
    rosbag2 = _yaml(metadata.get("rosbag2", {}).get("serialized_metadata", ""))
    rosbag2 = rosbag2 if isinstance(rosbag2, dict) else None
    duration = 0 if start is None else end - start
    return {
        "path": str(path),
        "size": size,
        "storage_identifier": "mcap",
        "profile": header.profile,
        "library": header.library,
        "message_count": count,
        "start_ns": start,
        "end_ns": end,
        "duration_ns": duration,
        "duration_s": duration / 1e9,
        "chunk_count": chunks,
        "compression": compression,
        "topics": topics,
        "types": sorted({t["type"] for t in topics if t["type"]}),
        "services": sorted(
            t["name"][: -len(SERVICE_EVENT_SUFFIX)]
            for t in topics
            if t["name"].endswith(SERVICE_EVENT_SUFFIX)
        ),
        "metadata": metadata,
        "rosbag2_metadata": rosbag2,
        "ros_distro": (rosbag2 or {}).get("ros_distro", ""),
    }


def _raw(schema: Schema | None, channel: Channel, m: Message) -> RawMessage:
    name = schema.name if schema else ""
    return RawMessage(channel.topic, name, m.data, m.log_time, m.publish_time, m.sequence)


def iter_raw(
    path: PathLike, topics: Iterable[str] | None = None, allow_truncated: bool = False
) -> Iterator[RawMessage]:
    """Yield the messages of a bag as raw CDR, in log-time order (file order if truncated).

    ``allow_truncated`` reads a truncated file up to its last complete chunk instead of
    raising :class:`TruncatedBagError`.
    """
    path = Path(path)
    wanted = None if topics is None else set(topics)
    try:
        _size, reader, _summary, handle = _open_complete(path)
    except TruncatedBagError:
        if not allow_truncated:
            raise
        result = ScanResult(size=_check_file(path))
        for record in _records(path, result):
            channel = result.channels.get(getattr(record, "channel_id", -1))
            if (
                isinstance(record, Message)
                and channel
                and (wanted is None or channel.topic in wanted)
            ):
                yield _raw(result.schemas.get(channel.schema_id), channel, record)
        return
    with handle:
        try:
            selected = None if wanted is None else sorted(wanted)
            for schema, channel, m in reader.iter_messages(topics=selected, log_time_order=True):
                yield _raw(schema, channel, m)
        except _DECODE_ERRORS as err:
            raise BagError(
                f"{path}: a chunk is unreadable ({err}); try `cst-ros bag recover`"
            ) from None


def recover(src: PathLike, dst: PathLike, overwrite: bool = False) -> dict[str, Any]:
    """Rewrite ``src`` (typically truncated) into a valid, finished bag at ``dst``.

    Everything in the complete chunks is kept: schemas and channel metadata as recorded,
    messages with their times and sequence numbers, the other metadata records (the
    ``rosbag2`` one is rebuilt, keeping its ``custom_data`` and ``ros_distro``).

    A chunk that is whole but corrupt (CRC, decompression) is skipped and every later one
    kept (MCAP chunks are independent); its messages are lost, said in
    ``skipped_chunks``.

    Returns
    -------
    dict
        ``src``, ``dst``, ``truncated``, ``reason``, ``messages``, ``chunks``, ``topics``
        (name -> count), ``lost_bytes``, ``skipped_chunks`` (offset, bytes, reason).
    """
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise BagError("recover needs a different output file than its input")
    if dst.exists() and not overwrite:
        raise BagError(f"{dst} already exists; choose another output or pass overwrite")
    _check_file(src)
    temp = dst.with_name(dst.name + ".partial")
    try:
        writer = BagWriter(temp, flush_interval=0, overwrite=True)
    except BaseException:  # e.g. a full disk: not even a 0-byte file is left
        temp.unlink(missing_ok=True)
        raise
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    counts: dict[str, int] = {}

    def add(channel: Channel) -> str:
        if channel.topic not in counts:
            schema = schemas.get(channel.schema_id)
            if schema is None:
                raise BagError(
                    f"{src}: topic {channel.topic} has no schema record; not a rosbag2 bag"
                )
            meta = channel.metadata
            writer.add_topic(
                channel.topic,
                schema.name,
                meta.get("offered_qos_profiles", ""),
                meta.get("topic_type_hash", ""),
                (schema.encoding, schema.data),
            )
            counts[channel.topic] = 0
        return channel.topic

    def on_record(record: Any) -> None:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Metadata) and record.name == "rosbag2":
            old = _yaml(record.metadata.get("serialized_metadata", "")) or {}
            if isinstance(old, dict):  # the counts are rebuilt from the data
                writer.update_metadata(
                    old.get("custom_data") or None, old.get("ros_distro") or None
                )
        elif isinstance(record, Metadata):
            writer.add_metadata(record.name, record.metadata)
        elif isinstance(record, Message) and record.channel_id in channels:
            channel = channels[record.channel_id]
            topic = add(channel)
            name = schemas[channel.schema_id].name
            writer.write(
                topic, name, record.data, record.log_time, record.publish_time, record.sequence
            )
            counts[topic] += 1

    # schemas and channels defined in a chunk that is then skipped as corrupt are also in
    # the summary of a finished file: with them, the later chunks' messages are kept
    try:
        with open(src, "rb") as handle:
            summary = SeekingReader(handle, validate_crcs=True).get_summary()
    except (*_DECODE_ERRORS, OSError):
        summary = None
    if summary is not None:
        schemas.update(summary.schemas)
        channels.update(summary.channels)
    try:
        result = scan(src, on_record, skip_corrupt=True)
        for channel in channels.values():  # topics without a message belong to the recording
            if channel.schema_id in schemas:
                add(channel)
        writer.close()
        os.replace(temp, dst)
    except BaseException:
        writer.abort()
        temp.unlink(missing_ok=True)
        raise
    return {
        "src": str(src),
        "dst": str(dst),
        "truncated": not result.complete,
        "reason": result.stop_reason,
        "messages": result.messages,
        "chunks": result.chunks,
        "topics": counts,
        "lost_bytes": (0 if result.complete else result.size - result.valid_until)
        + sum(size for _, size, _ in result.skipped),
        "skipped_chunks": [
            {"offset": offset, "bytes": size, "reason": reason}
            for offset, size, reason in result.skipped
        ],
    }
