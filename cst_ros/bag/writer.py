"""Write ROS 2 MCAP bags that ``ros2 bag info/play`` and Foxglove read.

What is written mirrors rosbag2's MCAP storage plugin in Jazzy
(``rosbag2_storage_mcap/src/mcap_storage.cpp``, ``rosbag2_storage/qos.cpp``,
``rosbag2_storage/yaml.hpp``):

* Header profile ``ros2``.
* One Schema per type: name ``pkg/msg/Type``, encoding ``ros2msg`` (see
  :mod:`cst_ros.bag.schema`).
* One Channel per topic, ``message_encoding`` ``cdr``, metadata
  ``offered_qos_profiles`` (``YAML::Dump`` of the publishers' QoS list, policy
  names as strings, durations as ``{sec, nsec}`` -- metadata version 9) and
  ``topic_type_hash`` (``RIHS01_...``).
* Messages with ``log_time`` = receive time and ``publish_time`` = send time.
* Summary with Statistics, chunk/message/metadata indexes.
* On :meth:`BagWriter.close`, one complete Metadata record ``rosbag2`` whose
  ``serialized_metadata`` is the ``YAML::Dump`` of the bag metadata (version
  9).  rosbag2 throws on a ``rosbag2`` record it cannot decode (broken YAML,
  or no ``serialized_metadata`` key, which makes it read the channels' QoS with
  the integer rules of version 8), so the record is written whole at close or
  not at all; without one rosbag2 assumes version 9 and uses the summary.

Crash safety: the file is written without a user-space buffer, so each chunk
reaches the kernel as soon as the mcap writer finishes it, and a chunk is also
closed when it has been open for ``flush_interval`` seconds.  After ``kill -9``
everything up to the last complete chunk is on disk (``reader.recover``
rebuilds the summary); a machine crash additionally needs the page cache
flushed, which ``fsync=True`` does at every chunk.
"""

from __future__ import annotations

import logging
import os
import re
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer

from .schema import SchemaError, message_definition, type_hash

__all__ = [
    "BagError",
    "BagWriter",
    "DEFAULT_CHUNK_SIZE",
    "METADATA_VERSION",
    "qos_profile_to_dict",
    "qos_profiles_to_yaml",
    "yaml_dump",
]

_LOG = logging.getLogger("cst_ros.bag")

#: The chunk size of the mcap C++ writer that rosbag2 uses (``mcap::DefaultChunkSize``).
DEFAULT_CHUNK_SIZE = 768 * 1024
#: rosbag2 metadata version of Jazzy (QoS policies serialized as strings).
METADATA_VERSION = 9
#: ``std::chrono::nanoseconds::max()``: rosbag2's starting time of a bag without messages.
_NO_START = 2**63 - 1
_LIBRARY = f"cst_ros.bag; {LIBRARY_IDENTIFIER}"


class BagError(Exception):
    """A bag could not be written, read or repaired; the message says why."""


# --------------------------------------------------------------------------------------
# YAML in the layout yaml-cpp's YAML::Dump produces (what rosbag2 writes).
# --------------------------------------------------------------------------------------

_PLAIN_RE = re.compile(r"^[A-Za-z0-9_./][A-Za-z0-9_./:\-]*$")
_RESERVED = re.compile(
    r"^(?:~|null|Null|NULL|true|True|TRUE|false|False|FALSE|y|Y|yes|Yes|YES|n|N|no|No|NO"
    r"|on|On|ON|off|Off|OFF|[-+]?(?:\.[0-9]+|[0-9][0-9_]*(?:\.[0-9_]*)?)(?:[eE][-+]?[0-9]+)?"
    r"|0x[0-9a-fA-F]+|0o[0-7]+|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$"
)


def _scalar(value: Any) -> str:
    if value is None:
        return "~"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    text = str(value)
    if _PLAIN_RE.match(text) and not _RESERVED.match(text) and not text.endswith(":"):
        return text
    # yaml-cpp double-quotes what cannot stay plain and escapes control characters.
    escaped = (
        text.replace("\\", "\\\\")
        .replace('"', '\\"')
        .replace("\n", "\\n")
        .replace("\t", "\\t")
        .replace("\r", "\\r")
    )
    return f'"{escaped}"'


def _emit(value: Any, indent: int, lines: list[str], prefix: str) -> None:
    """Append block-style lines for ``value``; ``prefix`` starts the first line."""
    pad = " " * indent
    if isinstance(value, Mapping):
        if not value:
            lines.append(f"{prefix}{{}}")
            return
        first = True
        for key, item in value.items():
            lead = prefix if first else pad
            first = False
            key_text = _scalar(str(key))
            if isinstance(item, Mapping) and item:
                lines.append(f"{lead}{key_text}:")
                _emit(item, indent + 2, lines, " " * (indent + 2))
            elif isinstance(item, (list, tuple)) and item:
                lines.append(f"{lead}{key_text}:")
                _emit(item, indent + 2, lines, " " * (indent + 2))
            elif isinstance(item, (list, tuple)):
                # yaml-cpp puts an empty flow sequence on its own, indented line.
                lines.append(f"{lead}{key_text}:")
                lines.append(f"{' ' * (indent + 2)}[]")
            elif isinstance(item, Mapping):
                lines.append(f"{lead}{key_text}:")
                lines.append(f"{' ' * (indent + 2)}{{}}")
            else:
                lines.append(f"{lead}{key_text}: {_scalar(item)}")
        return
    if isinstance(value, (list, tuple)):
        if not value:
            lines.append(f"{prefix}[]")
            return
        first = True
        for item in value:
            lead = prefix if first else pad
            first = False
            if isinstance(item, (Mapping, list, tuple)) and item:
                _emit(item, indent + 2, lines, f"{lead}- ")
            elif isinstance(item, Mapping):
                lines.append(f"{lead}- {{}}")
            elif isinstance(item, (list, tuple)):
                lines.append(f"{lead}- []")
            else:
                lines.append(f"{lead}- {_scalar(item)}")
        return
    lines.append(f"{prefix}{_scalar(value)}")


def yaml_dump(value: Any) -> str:
    """Serialize dicts/lists/scalars like yaml-cpp's ``YAML::Dump`` (no trailing newline)."""
    lines: list[str] = []
    _emit(value, 0, lines, "")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------
# QoS profiles as rosbag2 serializes them (rosbag2_storage/src/rosbag2_storage/qos.cpp).
# --------------------------------------------------------------------------------------

# rmw enum value -> rmw_qos_*_policy_to_str() (UNKNOWN is spelled out by rosbag2 itself).
_HISTORY = {0: "system_default", 1: "keep_last", 2: "keep_all", 3: "unknown"}
_RELIABILITY = {
    0: "system_default",
    1: "reliable",
    2: "best_effort",
    3: "unknown",
    4: "best_available",
}
_DURABILITY = {
    0: "system_default",
    1: "transient_local",
    2: "volatile",
    3: "unknown",
    4: "best_available",
}
_LIVELINESS = {
    0: "system_default",
    1: "automatic",
    3: "manual_by_topic",
    4: "unknown",
    5: "best_available",
}
_QOS_KEYS = (
    "history",
    "depth",
    "reliability",
    "durability",
    "deadline",
    "lifespan",
    "liveliness",
    "liveliness_lease_duration",
    "avoid_ros_namespace_conventions",
)


def _policy(value: Any, names: dict[int, str]) -> str:
    if isinstance(value, str):
        text = value.lower()
        if text not in names.values():
            raise ValueError(f"unknown QoS policy value {value!r}")
        return text
    number = int(getattr(value, "value", value))
    if number not in names:
        raise ValueError(f"unknown QoS policy value {value!r}")
    return names[number]


def _duration(value: Any) -> dict[str, int]:
    if isinstance(value, Mapping):
        return {"sec": int(value["sec"]), "nsec": int(value["nsec"])}
    nanoseconds = int(getattr(value, "nanoseconds", value))
    # rmw_time_t {sec, nsec}: RMW_DURATION_INFINITE (2^63-1 ns) becomes {9223372036, 854775807}.
    return {"sec": nanoseconds // 1_000_000_000, "nsec": nanoseconds % 1_000_000_000}


def qos_profile_to_dict(profile: Any) -> dict[str, Any]:
    """Convert an rclpy ``QoSProfile`` (or an equivalent dict) to rosbag2's v9 QoS mapping.

    Parameters
    ----------
    profile : rclpy.qos.QoSProfile or Mapping
        A profile as returned by ``Node.get_publishers_info_by_topic`` (or a
        dict with the same keys; policies as enum, int or rosbag2 string).

    Returns
    -------
    dict
        Keys in rosbag2's order: history, depth, reliability, durability,
        deadline, lifespan, liveliness, liveliness_lease_duration,
        avoid_ros_namespace_conventions.
    """
    get = (
        profile.get
        if isinstance(profile, Mapping)
        else lambda key, default=None: getattr(profile, key, default)
    )
    zero = {"sec": 0, "nsec": 0}
    return {
        "history": _policy(get("history", 3), _HISTORY),
        "depth": int(get("depth", 0) or 0),
        "reliability": _policy(get("reliability", 0), _RELIABILITY),
        "durability": _policy(get("durability", 0), _DURABILITY),
        "deadline": _duration(get("deadline", zero)),
        "lifespan": _duration(get("lifespan", zero)),
        "liveliness": _policy(get("liveliness", 0), _LIVELINESS),
        "liveliness_lease_duration": _duration(get("liveliness_lease_duration", zero)),
        "avoid_ros_namespace_conventions": bool(get("avoid_ros_namespace_conventions", False)),
    }


def qos_profiles_to_yaml(profiles: Iterable[Any]) -> str:
    """Return the ``offered_qos_profiles`` channel metadata string for ``profiles``."""
    return yaml_dump([qos_profile_to_dict(p) for p in profiles])


def _parse_qos_yaml(text: str) -> list[dict[str, Any]]:
    import yaml  # only needed when a caller hands over serialized QoS (recover, copies)

    if not text:
        return []
    loaded = yaml.safe_load(text)
    if not isinstance(loaded, list):
        raise ValueError("offered_qos_profiles is not a YAML list")
    return [qos_profile_to_dict(item) for item in loaded]


# --------------------------------------------------------------------------------------
# The writer
# --------------------------------------------------------------------------------------


class _RawFile:
    """Unbuffered sink for mcap.Writer: every record group goes straight to the kernel."""

    def __init__(self, fd: int, fsync: bool):
        self._fd = fd
        self._fsync = fsync
        self.position = 0

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            written = os.write(self._fd, view)
            view = view[written:]
        self.position += len(data)
        return len(data)

    def tell(self) -> int:
        return self.position

    def flush(self) -> None:
        if self._fsync:
            os.fsync(self._fd)


@dataclass
class _Topic:
    name: str
    type_name: str
    channel_id: int
    qos: list[dict[str, Any]]
    type_hash: str
    count: int = 0
    sequence: int = 0


@dataclass
class _Stats:
    count: int = 0
    start: int | None = None
    end: int | None = None
    bytes: int = 0


class BagWriter:
    """Write one ROS 2 MCAP bag file.

    Parameters
    ----------
    path : str or Path
        Output ``.mcap`` file; parent directories are created.
    chunk_size : int, optional
        Uncompressed chunk size in bytes (default: rosbag2's 768 KiB).  A
        crash loses at most the open chunk.
    compression : {'zstd', 'lz4', 'none'}, optional
        Chunk compression (default ``'zstd'``).
    flush_interval : float, optional
        Close a chunk that has been open this many seconds, so a slow topic
        is on disk within that time (default 1.0; ``0`` disables).
    write_metadata : bool, optional
        Write the ``rosbag2`` metadata record on close (default True).
    custom_data : mapping of str to str, optional
        rosbag2 ``custom_data`` stored in the metadata.
    ros_distro : str, optional
        Stored in the metadata; default ``$ROS_DISTRO`` or ``'jazzy'``.
    overwrite : bool, optional
        Replace an existing file instead of raising :class:`BagError`.
    fsync : bool, optional
        ``fsync`` after every chunk and on close (survives power loss, slower).

    Examples
    --------
    >>> with BagWriter('runs/demo/demo.mcap') as bag:           # doctest: +SKIP
    ...     bag.write('/chatter', 'std_msgs/msg/String', cdr, t_ns, t_ns)
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str = "zstd",
        flush_interval: float = 1.0,
        write_metadata: bool = True,
        custom_data: Mapping[str, str] | None = None,
        ros_distro: str | None = None,
        overwrite: bool = False,
        fsync: bool = False,
    ):
        self.path = Path(path)
        compressions = {
            "zstd": CompressionType.ZSTD,
            "lz4": CompressionType.LZ4,
            "none": CompressionType.NONE,
            "": CompressionType.NONE,
        }
        if compression not in compressions:
            raise BagError(f"unknown compression {compression!r} (use zstd, lz4 or none)")
        if chunk_size <= 0:
            raise BagError("chunk_size must be positive")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
        try:
            self._fd = os.open(self.path, flags, 0o644)
        except FileExistsError:
            raise BagError(f"{self.path} already exists; refusing to overwrite it") from None
        except OSError as err:
            raise BagError(f"cannot create {self.path}: {err.strerror}") from None
        self._fsync = fsync
        self._stream = _RawFile(self._fd, fsync)
        self._mcap = Writer(
            self._stream,
            chunk_size=chunk_size,
            compression=compressions[compression],
            index_types=IndexType.ALL,
            repeat_channels=True,
            repeat_schemas=True,
            use_chunking=True,
            use_statistics=True,
            use_summary_offsets=True,
            enable_crcs=True,
        )
        self._mcap.start(profile="ros2", library=_LIBRARY)
        self._lock = threading.RLock()
        self._topics: dict[str, _Topic] = {}
        self._schemas: dict[str, int] = {}
        self._stats = _Stats()
        self._flush_interval = float(flush_interval)
        self._chunk_opened = time.monotonic()
        self._pending = 0
        self._write_metadata = write_metadata
        self._custom_data = dict(custom_data or {})
        self._ros_distro = (
            ros_distro if ros_distro is not None else os.environ.get("ROS_DISTRO", "jazzy")
        )
        self._closed = False

    # -- topics -------------------------------------------------------------------------

    def add_topic(
        self,
        topic: str,
        type_name: str,
        offered_qos_profiles: None | str | Sequence[Any] = None,
        topic_type_hash: str | None = None,
        schema: tuple[str, bytes] | None = None,
    ) -> int:
        """Register a topic (a Channel) and its type's Schema; return the channel id.

        Parameters
        ----------
        topic : str
            Topic name, e.g. ``'/joint_states'``.
        type_name : str
            ``'pkg/msg/Type'``.
        offered_qos_profiles : list or str, optional
            The publishers' QoS (rclpy profiles or dicts), or the already
            serialized YAML string.  Default: none known (``[]``).
        topic_type_hash : str, optional
            ``RIHS01_...``; default: the installed type's hash.
        schema : (encoding, data), optional
            Use this schema instead of building one from the installed files
            (used to copy a bag without losing its recorded definitions).

        Raises
        ------
        BagError
            If the topic already exists with another type, or the bag is closed.
        """
        with self._lock:
            return self._add_topic_locked(
                topic, type_name, offered_qos_profiles, topic_type_hash, schema
            ).channel_id

    def _add_topic_locked(self, topic, type_name, qos, hash_, schema) -> _Topic:
        self._check_open()
        if topic in self._topics:
            existing = self._topics[topic]
            if existing.type_name != type_name:
                raise BagError(
                    f"topic {topic} is already recorded as {existing.type_name}, not {type_name}"
                )
            return existing
        if isinstance(qos, str):
            qos_yaml = qos  # kept verbatim: it is what the original recorder wrote
            try:
                profiles = _parse_qos_yaml(qos)
            except Exception as err:  # yaml.YAMLError, ValueError, KeyError, TypeError
                _LOG.warning(
                    "offered_qos_profiles of %s not understood (%s); "
                    "kept in the channel, left out of the bag metadata",
                    topic,
                    err,
                )
                profiles = []
        else:
            profiles = [qos_profile_to_dict(p) for p in (qos or [])]
            qos_yaml = yaml_dump(profiles)
        if hash_ is None:
            hash_ = type_hash(type_name)
        schema_id = self._schema_id(type_name, schema)
        channel_id = self._mcap.register_channel(
            topic=topic,
            message_encoding="cdr",
            schema_id=schema_id,
            metadata={"offered_qos_profiles": qos_yaml, "topic_type_hash": hash_},
        )
        record = _Topic(topic, type_name, channel_id, profiles, hash_)
        self._topics[topic] = record
        return record

    def _schema_id(self, type_name: str, schema: tuple[str, bytes] | None) -> int:
        if type_name in self._schemas:
            return self._schemas[type_name]
        if schema is not None:
            encoding, data = schema
        else:
            try:
                definition = message_definition(type_name)
                encoding, data = definition.encoding, definition.text.encode("utf-8")
            except SchemaError as err:
                # rosbag2 records such a topic with an empty 'unknown' definition too:
                # the data stays playable where the type is installed.
                _LOG.warning("no message definition for %s, schema left empty: %s", type_name, err)
                encoding, data = "unknown", b""
        schema_id = self._mcap.register_schema(name=type_name, encoding=encoding, data=data)
        self._schemas[type_name] = schema_id
        return schema_id

    # -- messages -----------------------------------------------------------------------

    def write(
        self,
        topic: str,
        type_name: str,
        cdr_bytes: bytes,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        sequence: int | None = None,
    ) -> None:
        """Append one serialized message.

        Parameters
        ----------
        topic, type_name : str
            The topic is registered on first use (QoS unknown) if
            :meth:`add_topic` was not called for it.
        cdr_bytes : bytes
            CDR data including the 4-byte encapsulation header.
        log_time_ns : int
            Receive time, ns since the Unix epoch.
        publish_time_ns : int, optional
            Send time; defaults to ``log_time_ns`` (as the MCAP spec asks).
        sequence : int, optional
            MCAP sequence; default: a per-channel counter starting at 1.
        """
        with self._lock:
            record = self._topics.get(topic)
            if record is None or record.type_name != type_name:
                record = self._add_topic_locked(topic, type_name, None, None, None)
            if log_time_ns < 0:
                raise BagError(f"negative log time {log_time_ns} on {topic}")
            publish = (
                log_time_ns if publish_time_ns is None or publish_time_ns < 0 else publish_time_ns
            )
            if sequence is None:
                record.sequence = (record.sequence + 1) & 0xFFFFFFFF
                sequence = record.sequence
            before = self._stream.position
            self._mcap.add_message(
                channel_id=record.channel_id,
                log_time=int(log_time_ns),
                data=cdr_bytes,
                publish_time=int(publish),
                sequence=int(sequence),
            )
            record.count += 1
            stats = self._stats
            stats.count += 1
            stats.bytes += len(cdr_bytes)
            stats.start = log_time_ns if stats.start is None else min(stats.start, log_time_ns)
            stats.end = log_time_ns if stats.end is None else max(stats.end, log_time_ns)
            if self._stream.position != before:
                # The mcap writer just closed a full chunk (it includes this message).
                self._chunk_opened = time.monotonic()
                self._pending = 0
            else:
                if self._pending == 0:
                    self._chunk_opened = time.monotonic()
                self._pending += 1
                self._flush_if_stale_locked()

    def flush(self) -> None:
        """Close the open chunk and hand everything written so far to the kernel."""
        with self._lock:
            self._check_open()
            self._mcap.flush()
            self._pending = 0
            self._chunk_opened = time.monotonic()

    def flush_if_stale(self) -> bool:
        """Close the open chunk if it is older than ``flush_interval``; return True if so."""
        with self._lock:
            if self._closed:
                return False
            return self._flush_if_stale_locked()

    def _flush_if_stale_locked(self) -> bool:
        if (
            self._pending
            and self._flush_interval > 0
            and time.monotonic() - self._chunk_opened >= self._flush_interval
        ):
            self._mcap.flush()
            self._pending = 0
            self._chunk_opened = time.monotonic()
            return True
        return False

    # -- summary ------------------------------------------------------------------------

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        return self._stats.count

    @property
    def topic_counts(self) -> dict[str, int]:
        """Messages written so far, per topic."""
        with self._lock:
            return {name: t.count for name, t in self._topics.items()}

    @property
    def bytes_written(self) -> int:
        """Bytes handed to the kernel so far (the open chunk is not included)."""
        return self._stream.position

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run."""
        return self._closed

    def bag_metadata(self) -> dict[str, Any]:
        """Return the rosbag2 ``BagMetadata`` (version 9) of what was written so far."""
        with self._lock:
            start = self._stats.start if self._stats.start is not None else _NO_START
            duration = (
                (self._stats.end - self._stats.start) if self._stats.start is not None else 0
            )
            name = self.path.name
            return {
                "version": METADATA_VERSION,
                "storage_identifier": "mcap",
                "duration": {"nanoseconds": duration},
                "starting_time": {"nanoseconds_since_epoch": start},
                "message_count": self._stats.count,
                "topics_with_message_count": [
                    {
                        "topic_metadata": {
                            "name": t.name,
                            "type": t.type_name,
                            "serialization_format": "cdr",
                            "offered_qos_profiles": t.qos,
                            "type_description_hash": t.type_hash,
                        },
                        "message_count": t.count,
                    }
                    for t in self._topics.values()
                ],
                # rosbag2's own (file/message) compression; MCAP chunk compression is not it.
                "compression_format": "",
                "compression_mode": "",
                "relative_file_paths": [name],
                "files": [
                    {
                        "path": name,
                        "starting_time": {"nanoseconds_since_epoch": start},
                        "duration": {"nanoseconds": duration},
                        "message_count": self._stats.count,
                    }
                ],
                "custom_data": dict(self._custom_data) or None,
                "ros_distro": self._ros_distro,
            }

    def update_metadata(
        self, custom_data: Mapping[str, str] | None = None, ros_distro: str | None = None
    ) -> None:
        """Replace ``custom_data`` and/or ``ros_distro`` of the metadata written on close."""
        with self._lock:
            if custom_data is not None:
                self._custom_data = {str(k): str(v) for k, v in custom_data.items()}
            if ros_distro is not None:
                self._ros_distro = str(ros_distro)

    def serialized_metadata(self) -> str:
        """Return :meth:`bag_metadata` as rosbag2 stores it in the ``rosbag2`` record."""
        return yaml_dump(self.bag_metadata())

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write an extra MCAP Metadata record (``name='rosbag2'`` is reserved for close)."""
        if name == "rosbag2":
            raise BagError("the 'rosbag2' metadata record is written by close()")
        with self._lock:
            self._check_open()
            self._mcap.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def close(self) -> None:
        """Finish the file: last chunk, ``rosbag2`` metadata, summary, footer.  Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._mcap.flush()
                if self._write_metadata:
                    self._mcap.add_metadata(
                        "rosbag2", {"serialized_metadata": self.serialized_metadata()}
                    )
                self._mcap.finish()
                os.fsync(self._fd)
            finally:
                os.close(self._fd)

    def abort(self) -> None:
        """Close the file descriptor without finishing (leaves a truncated, recoverable file)."""
        with self._lock:
            if not self._closed:
                self._closed = True
                os.close(self._fd)

    def _check_open(self) -> None:
        if self._closed:
            raise BagError(f"{self.path} is already closed")

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):  # pragma: no cover - safety net only
        if not getattr(self, "_closed", True):
            try:
                self.close()
            except Exception:
                pass
