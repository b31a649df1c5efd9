"""Read ROS 2 MCAP bags, explain what is wrong with bad ones, and repair truncated ones.

* :func:`bag_info` -- what ``ros2 bag info`` shows (topics, types, counts,
  duration, size, ...) as a dict; :func:`format_info` renders it.
* :func:`iter_raw` -- the raw CDR messages in log-time order.
* :func:`recover` -- rewrite a truncated file (recorder killed, disk full)
  into a valid bag holding every message of its complete chunks.

Every failure is a :class:`BagError` whose message says what is wrong with the
file in words (empty, not MCAP, another profile, truncated and how much is
recoverable) -- callers print it, never a traceback.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, NamedTuple

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema, Statistics
from mcap.stream_reader import breakup_chunk

from .writer import DEFAULT_CHUNK_SIZE, BagError, BagWriter

__all__ = [
    "BagError",
    "RawMessage",
    "TruncatedBagError",
    "bag_info",
    "format_info",
    "iter_raw",
    "recover",
    "scan",
]

_MAGIC = b"\x89MCAP0\r\n"
# What a torn or corrupted record raises while being parsed: CRC mismatches are
# ValueErrors, zstd raises ZstdError, lz4 RuntimeError, short reads EndOfFile (McapError).
_DECODE_ERRORS = (
    McapError,
    ValueError,
    struct.error,
    UnicodeDecodeError,
    zlib.error,
    zstandard.ZstdError,
    RuntimeError,
    EOFError,
)
_FOOTER_LENGTH = 1 + 8 + 8 + 8 + 4  # opcode + length + summary_start + offset_start + crc
PathLike = str | os.PathLike


class TruncatedBagError(BagError):
    """The file has no footer (the writer died); ``scan`` says what survived.

    Attributes
    ----------
    scan : ScanResult
        What a linear scan of the file found (complete chunks, messages, ...).
    """

    def __init__(self, message: str, scan_result: ScanResult):
        super().__init__(message)
        self.scan = scan_result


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

    Attributes
    ----------
    size : int
        File size in bytes.
    header : Header or None
        The Header record.
    complete : bool
        The Footer and closing magic were found.
    chunks : int
        Complete, intact chunks.
    messages : int
        Messages in those chunks (plus unchunked ones).
    valid_until : int
        Offset after the last complete record of the data section.
    stop_reason : str
        Why the scan stopped before a Footer (empty when complete).
    """

    size: int
    header: Header | None = None
    complete: bool = False
    chunks: int = 0
    messages: int = 0
    valid_until: int = 0
    stop_reason: str = ""
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    channel_counts: dict[int, int] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)
    start_ns: int | None = None
    end_ns: int | None = None


# --------------------------------------------------------------------------------------
# Checks shared by every entry point
# --------------------------------------------------------------------------------------


def _check_file(path: Path) -> int:
    """Return the size of ``path`` or raise BagError if it cannot be an MCAP file."""
    if not path.exists():
        raise BagError(f"{path}: no such file")
    if path.is_dir():
        raise BagError(f"{path} is a directory; give the .mcap file inside it")
    size = path.stat().st_size
    if size == 0:
        raise BagError(
            f"{path} is empty (0 bytes): the recorder wrote nothing, "
            "there is nothing to read or recover"
        )
    with open(path, "rb") as handle:
        start = handle.read(len(_MAGIC))
    if start != _MAGIC[: len(start)] or len(start) < len(_MAGIC):
        if start == _MAGIC[: len(start)]:
            raise BagError(
                f"{path} is truncated inside the MCAP magic ({size} bytes): nothing to recover"
            )
        raise BagError(
            f"{path} is not an MCAP file (it starts with {start!r}, "
            f"an MCAP file starts with {_MAGIC!r})"
        )
    return size


def _check_profile(path: Path, header: Header | None) -> None:
    if header is None:
        raise BagError(f"{path} has no MCAP Header record: not a valid MCAP file")
    if header.profile != "ros2":
        shown = f"profile {header.profile!r}" if header.profile else "no profile"
        raise BagError(
            f"{path} is an MCAP file with {shown} (written by {header.library or 'unknown'}), "
            "not a ROS 2 bag (profile 'ros2'); it cannot be read or played as one"
        )


def _has_footer(path: Path, size: int) -> bool:
    if size < 2 * len(_MAGIC) + _FOOTER_LENGTH:
        return False
    with open(path, "rb") as handle:
        handle.seek(size - len(_MAGIC) - _FOOTER_LENGTH)
        tail = handle.read()
    return tail[-len(_MAGIC) :] == _MAGIC and tail[0] == Opcode.FOOTER


def _parse(cls, body: bytes, length: int = 0):
    stream = ReadDataStream(io.BytesIO(body))
    return cls.read(stream, length) if cls is Message else cls.read(stream)


# --------------------------------------------------------------------------------------
# Linear scan (works on truncated files)
# --------------------------------------------------------------------------------------


def scan(path: PathLike, on_record: Callable[[Any], None] | None = None) -> ScanResult:
    """Walk an MCAP file record by record, stopping at the first incomplete one.

    Parameters
    ----------
    path : path-like
        The file.
    on_record : callable, optional
        Called with every Schema, Channel, Message (in file order, chunk
        contents expanded) and Metadata record of the data section.

    Returns
    -------
    ScanResult

    Raises
    ------
    BagError
        For files that are empty, not MCAP at all, or not ROS 2 bags.
    """
    path = Path(path)
    result = ScanResult(size=_check_file(path), valid_until=len(_MAGIC))
    for record in _walk(path, result):
        if on_record is not None:
            on_record(record)
    return result


def _walk(path: Path, result: ScanResult) -> Iterator[Any]:
    """Yield the data-section records of ``path`` while filling ``result``."""
    size = result.size
    in_data_section = True

    def account(record):
        if isinstance(record, Schema):
            result.schemas[record.id] = record
        elif isinstance(record, Channel):
            result.channels[record.id] = record
        elif isinstance(record, Message):
            result.messages += 1
            result.channel_counts[record.channel_id] = (
                result.channel_counts.get(record.channel_id, 0) + 1
            )
            t = record.log_time
            result.start_ns = t if result.start_ns is None else min(result.start_ns, t)
            result.end_ns = t if result.end_ns is None else max(result.end_ns, t)
        elif isinstance(record, Metadata):
            result.metadata.append(record)
        return record

    with open(path, "rb") as handle:
        handle.seek(len(_MAGIC))
        offset = len(_MAGIC)
        while True:
            head = handle.read(9)
            if len(head) < 9:
                result.stop_reason = (
                    "the file ends without a footer"
                    if not head
                    else f"the file ends inside a record header at byte {offset}"
                )
                break
            opcode, length = struct.unpack("<BQ", head)
            if length > size - offset - 9:
                name = Opcode(opcode).name if opcode in Opcode._value2member_map_ else opcode
                result.stop_reason = (
                    f"the last {name} record at byte {offset} is cut off "
                    f"({size - offset - 9} of {length} bytes present)"
                )
                break
            body = handle.read(length)
            records: list[Any] = []
            try:
                if opcode == Opcode.HEADER:
                    result.header = _parse(Header, body)
                    _check_profile(path, result.header)
                elif result.header is None:
                    raise BagError(f"{path} does not start with an MCAP Header record")
                elif opcode == Opcode.FOOTER:
                    _parse(Footer, body)
                    if handle.read(len(_MAGIC)) == _MAGIC:
                        result.complete = True
                    else:
                        result.stop_reason = "the footer is not followed by the closing magic"
                    break
                elif opcode == Opcode.DATA_END:
                    in_data_section = False
                elif not in_data_section:
                    pass  # summary section: repeats what the data section already held
                elif opcode == Opcode.CHUNK:
                    # Decompress and check the CRC before counting: a torn chunk is lost.
                    records = breakup_chunk(_parse(Chunk, body), validate_crc=True)
                    result.chunks += 1
                elif opcode == Opcode.SCHEMA:
                    records = [_parse(Schema, body)]
                elif opcode == Opcode.CHANNEL:
                    records = [_parse(Channel, body)]
                elif opcode == Opcode.MESSAGE:
                    records = [_parse(Message, body, length)]
                elif opcode == Opcode.METADATA:
                    records = [_parse(Metadata, body)]
            except BagError:
                raise
            except _DECODE_ERRORS as err:
                result.stop_reason = (
                    f"the record at byte {offset} is corrupt ({type(err).__name__}: {err})"
                )
                break
            offset += 9 + length
            if in_data_section or opcode == Opcode.DATA_END:
                result.valid_until = offset
            for record in records:
                yield account(record)
    if result.header is None:
        raise BagError(f"{path} is truncated before its MCAP Header record: nothing to recover")


def _truncation_message(path: Path, result: ScanResult) -> str:
    lost = result.size - result.valid_until
    return (
        f"{path} is truncated: {result.stop_reason} (the recorder was probably killed "
        f"before it could finish the file). {result.chunks} complete chunk(s) with "
        f"{result.messages} message(s) on {len(result.channel_counts)} topic(s) can be "
        f"recovered; the last {lost} byte(s) are lost. Repair it with "
        f"`bag recover {path} <new.mcap>`."
    )


# --------------------------------------------------------------------------------------
# Complete files: summary fast path
# --------------------------------------------------------------------------------------


def _open_complete(path: Path):
    """Return (size, reader, header, summary, open handle) of a finished file, else raise."""
    size = _check_file(path)
    if not _has_footer(path, size):
        result = scan(path)
        if result.complete:  # a footer exists, but bytes follow the closing magic
            raise BagError(f"{path} has data after its MCAP footer; rewrite it with `bag recover`")
        raise TruncatedBagError(_truncation_message(path, result), result)
    handle = open(path, "rb")
    try:
        reader = SeekingReader(handle, validate_crcs=True)
        header = reader.get_header()
        _check_profile(path, header)
        summary = reader.get_summary()
    except BagError:
        handle.close()
        raise
    except _DECODE_ERRORS as err:
        handle.close()
        raise BagError(
            f"{path} has an unreadable MCAP summary ({err}); try `bag recover` to rebuild it"
        ) from None
    return size, reader, header, summary, handle


def _yaml_load(text: str) -> Any:
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return None


def _topic_entry(channel: Channel, schema: Schema | None, count: int) -> dict[str, Any]:
    qos_text = channel.metadata.get("offered_qos_profiles", "")
    qos = _yaml_load(qos_text) if qos_text else []
    return {
        "name": channel.topic,
        "type": schema.name if schema is not None else "",
        "count": count,
        "serialization_format": channel.message_encoding,
        "offered_qos_profiles": qos if isinstance(qos, list) else [],
        "type_hash": channel.metadata.get("topic_type_hash", ""),
        "schema_encoding": schema.encoding if schema is not None else "",
    }


def bag_info(path: PathLike) -> dict[str, Any]:
    """Describe a bag like ``ros2 bag info`` does.

    Parameters
    ----------
    path : path-like
        A ``.mcap`` file written with the ``ros2`` profile.

    Returns
    -------
    dict
        ``path``, ``size`` (bytes), ``storage_identifier``, ``profile``,
        ``library``, ``message_count``, ``start_ns``, ``end_ns``,
        ``duration_ns``, ``duration_s``, ``chunk_count``, ``compression``
        (list), ``topics`` (list of dicts: ``name``, ``type``, ``count``,
        ``serialization_format``, ``offered_qos_profiles``, ``type_hash``,
        ``schema_encoding``; sorted by name), ``types`` (sorted list),
        ``services`` (service names recorded through ``/_service_event``
        topics), ``metadata`` (MCAP Metadata records by name),
        ``rosbag2_metadata`` (the parsed ``serialized_metadata`` or None) and
        ``ros_distro``.

    Raises
    ------
    BagError
        Missing, empty, non-MCAP or non-ROS 2 file; :class:`TruncatedBagError`
        (a BagError) for a file without footer, saying what can be recovered.
    """
    path = Path(path)
    size, reader, header, summary, handle = _open_complete(path)
    try:
        metadata: dict[str, dict[str, str]] = {}
        try:
            for record in reader.iter_metadata():
                metadata[record.name] = dict(record.metadata)
        except _DECODE_ERRORS as err:
            raise BagError(f"{path}: a metadata record is unreadable ({err})") from None
        if summary is None or summary.statistics is None:
            # A writer without summary/statistics: count by scanning (ros2 bag info would fail).
            result = scan(path)
            schemas, channels = result.schemas, result.channels
            counts = result.channel_counts
            message_count, start, end = result.messages, result.start_ns, result.end_ns
            chunk_count = result.chunks
            compression = []
        else:
            stats: Statistics = summary.statistics
            schemas, channels = summary.schemas, summary.channels
            counts = dict(stats.channel_message_counts)
            message_count = stats.message_count
            start = stats.message_start_time if message_count else None
            end = stats.message_end_time if message_count else None
            chunk_count = stats.chunk_count
            compression = sorted({c.compression or "none" for c in summary.chunk_indexes})
    finally:
        handle.close()
    topics = [
        _topic_entry(ch, schemas.get(ch.schema_id), counts.get(ch.id, 0))
        for ch in channels.values()
    ]
    topics.sort(key=lambda t: t["name"])
    rosbag2 = None
    if "rosbag2" in metadata and "serialized_metadata" in metadata["rosbag2"]:
        loaded = _yaml_load(metadata["rosbag2"]["serialized_metadata"])
        rosbag2 = loaded if isinstance(loaded, dict) else None
    duration = (end - start) if start is not None else 0
    suffix = "/_service_event"
    return {
        "path": str(path),
        "size": size,
        "storage_identifier": "mcap",
        "profile": header.profile,
        "library": header.library,
        "message_count": message_count,
        "start_ns": start,
        "end_ns": end,
        "duration_ns": duration,
        "duration_s": duration / 1e9,
        "chunk_count": chunk_count,
        "compression": compression,
        "topics": topics,
        "types": sorted({t["type"] for t in topics if t["type"]}),
        "services": sorted(
            t["name"][: -len(suffix)] for t in topics if t["name"].endswith(suffix)
        ),
        "metadata": metadata,
        "rosbag2_metadata": rosbag2,
        "ros_distro": (rosbag2 or {}).get("ros_distro", "")
        or metadata.get("rosbag2", {}).get("ROS_DISTRO", ""),
    }


def _human_size(size: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if size < 1024 or unit == "GiB":
            return f"{size:.1f} {unit}" if unit != "B" else f"{int(size)} B"
        size /= 1024
    return f"{size:.1f} TiB"


def _stamp(ns: int | None) -> str:
    if ns is None:
        return "-"
    moment = datetime.fromtimestamp(ns / 1e9, tz=timezone.utc).astimezone()
    return f"{moment.strftime('%b %d %Y %H:%M:%S.%f')[:-3]} ({ns / 1e9:.3f})"


def format_info(info: dict[str, Any]) -> str:
    """Render :func:`bag_info` output in the layout of ``ros2 bag info``."""
    pad = " " * 19
    lines = [
        f"Files:             {info['path']}",
        f"Bag size:          {_human_size(info['size'])}",
        f"Storage id:        {info['storage_identifier']}",
        f"ROS Distro:        {info['ros_distro'] or 'unknown'}",
        f"Duration:          {info['duration_s']:.3f}s",
        f"Start:             {_stamp(info['start_ns'])}",
        f"End:               {_stamp(info['end_ns'])}",
        f"Messages:          {info['message_count']}",
        f"Chunks:            {info['chunk_count']} ({', '.join(info['compression']) or '-'})",
    ]
    regular = [t for t in info["topics"] if not t["name"].endswith("/_service_event")]
    services = [t for t in info["topics"] if t["name"].endswith("/_service_event")]
    for index, topic in enumerate(regular):
        lead = "Topic information: " if index == 0 else pad
        lines.append(
            f"{lead}Topic: {topic['name']} | Type: {topic['type']} | "
            f"Count: {topic['count']} | Serialization Format: "
            f"{topic['serialization_format']}"
        )
    if not regular:
        lines.append("Topic information: ")
    lines.append(f"Services:          {len(services)}")
    for index, topic in enumerate(services):
        lead = "Service information: " if index == 0 else pad + "  "
        name = topic["name"][: -len("/_service_event")]
        kind = (
            topic["type"][: -len("_Event")] if topic["type"].endswith("_Event") else topic["type"]
        )
        lines.append(
            f"{lead}Service: {name} | Type: {kind} | Event Count: {topic['count']} | "
            f"Serialization Format: {topic['serialization_format']}"
        )
    return "\n".join(lines)


# --------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------


def iter_raw(
    path: PathLike, topics: Iterable[str] | None = None, allow_truncated: bool = False
) -> Iterator[RawMessage]:
    """Yield the recorded messages of a bag as raw CDR bytes.

    Parameters
    ----------
    path : path-like
        The bag.
    topics : iterable of str, optional
        Only these topics (default: all).
    allow_truncated : bool, optional
        Read a truncated file up to its last complete chunk (file order)
        instead of raising :class:`TruncatedBagError`.

    Yields
    ------
    RawMessage
        In log-time order for finished files.
    """
    path = Path(path)
    wanted = set(topics) if topics is not None else None
    try:
        size, reader, header, summary, handle = _open_complete(path)
    except TruncatedBagError:
        if not allow_truncated:
            raise
        yield from _iter_truncated(path, wanted)
        return
    try:
        try:
            for schema, channel, message in reader.iter_messages(
                topics=sorted(wanted) if wanted is not None else None, log_time_order=True
            ):
                yield RawMessage(
                    channel.topic,
                    schema.name if schema else "",
                    message.data,
                    message.log_time,
                    message.publish_time,
                    message.sequence,
                )
        except _DECODE_ERRORS as err:
            raise BagError(f"{path}: a chunk is unreadable ({err}); try `bag recover`") from None
    finally:
        handle.close()


def _iter_truncated(path: Path, wanted: set | None) -> Iterator[RawMessage]:
    result = ScanResult(size=_check_file(path), valid_until=len(_MAGIC))
    for record in _walk(path, result):
        if not isinstance(record, Message):
            continue
        channel = result.channels.get(record.channel_id)
        if channel is None or (wanted is not None and channel.topic not in wanted):
            continue
        schema = result.schemas.get(channel.schema_id)
        yield RawMessage(
            channel.topic,
            schema.name if schema else "",
            record.data,
            record.log_time,
            record.publish_time,
            record.sequence,
        )


# --------------------------------------------------------------------------------------
# Repair
# --------------------------------------------------------------------------------------


def recover(src: PathLike, dst: PathLike, overwrite: bool = False) -> dict[str, Any]:
    """Rewrite ``src`` (typically truncated) into a valid, finished bag at ``dst``.

    Everything in the complete chunks is kept: schemas and channel metadata as
    recorded, messages with their times and sequence numbers, extra metadata
    records.  A fresh ``rosbag2`` metadata record and summary are written.

    Parameters
    ----------
    src, dst : path-like
        Input and output files (must differ).
    overwrite : bool, optional
        Replace an existing ``dst``.

    Returns
    -------
    dict
        ``src``, ``dst``, ``truncated`` (bool), ``reason``, ``messages``,
        ``chunks``, ``topics`` (name -> count), ``lost_bytes``.

    Raises
    ------
    BagError
        If ``src`` is empty, not MCAP or not a ROS 2 bag, or ``dst`` exists.
    """
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise BagError("recover needs a different output file than its input")
    if dst.exists() and not overwrite:
        raise BagError(f"{dst} already exists; choose another output or pass overwrite")
    _check_file(src)
    temp = dst.with_name(dst.name + ".partial")
    if temp.exists():
        temp.unlink()
    writer = BagWriter(temp, chunk_size=DEFAULT_CHUNK_SIZE, flush_interval=0)
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    registered: dict[int, str] = {}
    counts: dict[str, int] = {}

    def on_record(record):
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Metadata):
            if record.name == "rosbag2":
                # Keep what the old bag said about itself; counts are rebuilt from the data.
                old = _yaml_load(record.metadata.get("serialized_metadata", "")) or {}
                if isinstance(old, dict):
                    writer.update_metadata(
                        custom_data=old.get("custom_data") or None,
                        ros_distro=old.get("ros_distro") or None,
                    )
            else:
                writer.add_metadata(record.name, record.metadata)
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                return  # a message whose channel record was lost cannot be decoded
            topic = registered.get(channel.id)
            if topic is None:
                schema = schemas.get(channel.schema_id)
                if schema is None:
                    raise BagError(
                        f"{src}: topic {channel.topic} has no schema record; "
                        "it is not a rosbag2-style bag"
                    )
                writer.add_topic(
                    channel.topic,
                    schema.name,
                    channel.metadata.get("offered_qos_profiles", ""),
                    channel.metadata.get("topic_type_hash", ""),
                    schema=(schema.encoding, schema.data),
                )
                topic = registered[channel.id] = channel.topic
            writer.write(
                topic,
                schemas[channel.schema_id].name,
                record.data,
                record.log_time,
                record.publish_time,
                record.sequence,
            )
            counts[topic] = counts.get(topic, 0) + 1

    try:
        result = scan(src, on_record)
        # Channels that never got a message are still part of the recording.
        for channel in channels.values():
            if channel.id not in registered and channel.schema_id in schemas:
                schema = schemas[channel.schema_id]
                writer.add_topic(
                    channel.topic,
                    schema.name,
                    channel.metadata.get("offered_qos_profiles", ""),
                    channel.metadata.get("topic_type_hash", ""),
                    schema=(schema.encoding, schema.data),
                )
                counts.setdefault(channel.topic, 0)
        writer.close()
        os.replace(temp, dst)
    except BaseException:
        writer.abort()
        if temp.exists():
            temp.unlink()
        raise
    return {
        "src": str(src),
        "dst": str(dst),
        "truncated": not result.complete,
        "reason": result.stop_reason,
        "messages": result.messages,
        "chunks": result.chunks,
        "topics": counts,
        "lost_bytes": 0 if result.complete else result.size - result.valid_until,
    }
