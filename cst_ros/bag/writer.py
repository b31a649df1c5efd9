"""Write ROS 2 MCAP bags as rosbag2's MCAP storage plugin does (Jazzy, metadata version 9).

The records are ``mcap``'s ``Writer``: header profile ``ros2``; one ``ros2msg`` schema per
type (:mod:`cst_ros.bag.schema`); one ``cdr`` channel per topic with the metadata
``offered_qos_profiles`` (YAML list of the publishers' QoS, policies as strings) and
``topic_type_hash``; messages with ``log_time`` = receive time and ``publish_time`` = send
time; zstd chunks; a summary with statistics and indexes. ``close`` adds one ``rosbag2``
metadata record whose ``serialized_metadata`` is the YAML of the bag metadata: rosbag2
throws on a partial one, so it is written whole at close or not at all.

What is ours: the file is written without a user-space buffer, so every chunk reaches the
kernel when ``mcap`` finishes it, and a chunk open for ``flush_interval`` seconds is closed
(``Writer.flush``). After ``kill -9`` everything up to the last closed chunk is on disk
(:func:`cst_ros.bag.reader.recover` rebuilds the summary); ``fsync=True`` also survives a
machine crash.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer

from .schema import SchemaError, message_definition, type_hash

__all__ = [
    "BagError",
    "BagWriter",
    "DEFAULT_CHUNK_SIZE",
    "qos_profile_to_dict",
    "qos_profiles_to_yaml",
    "yaml_dump",
]

_LOG = logging.getLogger("cst_ros.bag")
#: The chunk size of the mcap C++ writer that rosbag2 uses (``mcap::DefaultChunkSize``).
DEFAULT_CHUNK_SIZE = 768 * 1024
_NO_START = 2**63 - 1  # rosbag2's starting time of a bag without messages
_COMPRESSION = {name: CompressionType[name.upper()] for name in ("zstd", "lz4", "none")}
# rmw enum value -> rosbag2's string (rosbag2_storage/qos.cpp)
_POLICIES = {
    "history": ("system_default", "keep_last", "keep_all", "unknown"),
    "reliability": ("system_default", "reliable", "best_effort", "unknown", "best_available"),
    "durability": ("system_default", "transient_local", "volatile", "unknown", "best_available"),
    # (rmw has no liveliness 2: RMW_QOS_POLICY_LIVELINESS_MANUAL_BY_NODE was removed)
    "liveliness": (
        "system_default",
        "automatic",
        "",
        "manual_by_topic",
        "unknown",
        "best_available",
    ),
}


class BagError(Exception):
    """A bag could not be written, read or repaired; the message says why."""


def yaml_dump(value: Any) -> str:
    """Block-style YAML, keys in order, no final newline (as rosbag2's yaml-cpp writes)."""
    text = yaml.safe_dump(value, sort_keys=False, default_flow_style=False, width=2**31)
    return text.removesuffix("\n")


def qos_profile_to_dict(profile: Any) -> dict[str, Any]:
    """Convert an rclpy ``QoSProfile`` (or a dict with its keys) to rosbag2's v9 QoS mapping.

    Policies may be enums, ints or rosbag2's strings; durations ``Duration``, ns or
    ``{sec, nsec}`` (infinite = 2^63-1 ns = ``{9223372036, 854775807}``).
    """
    get = profile.get if isinstance(profile, Mapping) else lambda k, d: getattr(profile, k, d)

    def policy(key: str, default: int) -> str:
        value, names = get(key, default), _POLICIES[key]
        if isinstance(value, str) and value.lower() in names:
            return value.lower()
        number = value if isinstance(value, str) else int(getattr(value, "value", value))
        if not isinstance(number, int) or not 0 <= number < len(names) or not names[number]:
            raise ValueError(f"unknown QoS {key} {value!r}")
        return names[number]

    def duration(key: str) -> dict[str, int]:
        value = get(key, 0)
        if isinstance(value, Mapping):
            return {"sec": int(value["sec"]), "nsec": int(value["nsec"])}
        ns = int(getattr(value, "nanoseconds", value))
        return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}

    return {
        "history": policy("history", 3),
        "depth": int(get("depth", 0) or 0),
        "reliability": policy("reliability", 0),
        "durability": policy("durability", 0),
        "deadline": duration("deadline"),
        "lifespan": duration("lifespan"),
        "liveliness": policy("liveliness", 0),
        "liveliness_lease_duration": duration("liveliness_lease_duration"),
        "avoid_ros_namespace_conventions": bool(get("avoid_ros_namespace_conventions", False)),
    }


def qos_profiles_to_yaml(profiles: Iterable[Any]) -> str:
    """Return the ``offered_qos_profiles`` channel metadata string for ``profiles``."""
    return yaml_dump([qos_profile_to_dict(p) for p in profiles])


class _RawFile:
    """Unbuffered sink for ``mcap.Writer``: what it writes goes straight to the kernel."""

    def __init__(self, fd: int, fsync: bool):
        self.fd, self.fsync, self.position = fd, fsync, 0

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            view = view[os.write(self.fd, view) :]
        self.position += len(data)
        return len(data)

    def tell(self) -> int:
        return self.position

    def flush(self) -> None:
        if self.fsync:
            os.fsync(self.fd)


def disk_of(path: str | os.PathLike) -> tuple[str, int, int]:
    """(mount point, free bytes, size in bytes) of the file system that holds ``path``
    (its nearest existing directory)."""
    where = os.path.abspath(path)
    while not os.path.isdir(where):
        where = os.path.dirname(where)
    st = os.statvfs(where)
    mount = where
    while not os.path.ismount(mount):
        mount = os.path.dirname(mount)
    return mount, st.f_bavail * st.f_frsize, st.f_blocks * st.f_frsize


def disk_text(path: str | os.PathLike) -> str:
    """'the disk of /mnt: 0.0 MB free of 3.1 MB': where ``path`` is written."""
    mount, free, size = disk_of(path)
    return f"the disk of {mount}: {free / 1e6:.1f} MB free of {size / 1e6:.1f} MB"


class BagWriter:
    """Write one ROS 2 MCAP bag file (thread-safe).

    Parameters
    ----------
    path : str or Path
        Output ``.mcap`` file; parent directories are created.
    chunk_size : int
        Uncompressed chunk size in bytes (rosbag2's 768 KiB).
    compression : {'zstd', 'lz4', 'none'}
        Chunk compression.
    flush_interval : float
        Close a chunk open this many seconds, so a slow topic is on disk within that time
        (``0`` disables).
    write_metadata : bool
        Write the ``rosbag2`` metadata record on close.
    custom_data : mapping of str to str, optional
        rosbag2 ``custom_data`` of the metadata.
    ros_distro : str, optional
        Default ``$ROS_DISTRO`` or ``'jazzy'``.
    overwrite : bool
        Replace an existing file instead of raising :class:`BagError`.
    fsync : bool
        ``fsync`` at every chunk and on close.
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
        if compression not in _COMPRESSION:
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
        self._stream = _RawFile(self._fd, fsync)
        self._mcap = Writer(
            self._stream,
            chunk_size=chunk_size,
            compression=_COMPRESSION[compression],
            index_types=IndexType.ALL,
        )
        self._mcap.start(profile="ros2", library=f"cst_ros.bag; {LIBRARY_IDENTIFIER}")
        self._lock = threading.RLock()
        # topic -> [type, channel id, QoS dicts, type hash, count, sequence]
        self._topics: dict[str, list] = {}
        self._schemas: dict[str, int] = {}
        self.message_count = 0
        self._start = self._end = None
        self._flush_interval = float(flush_interval)
        self._chunk_opened: float | None = None  # monotonic time of the open chunk's 1st message
        self._write_metadata = write_metadata
        self._custom_data = dict(custom_data or {})
        self._ros_distro = ros_distro or os.environ.get("ROS_DISTRO", "jazzy")
        self.closed = False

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
        offered_qos_profiles : list or str, optional
            The publishers' QoS (rclpy profiles or dicts), or the serialized YAML, kept
            verbatim (a copied bag). Default: none known.
        topic_type_hash : str, optional
            ``RIHS01_...``; default: the installed type's hash.
        schema : (encoding, data), optional
            The schema to store instead of the installed definition (a copied bag).
        """
        with self._lock:
            return self._add_topic(
                topic, type_name, offered_qos_profiles, topic_type_hash, schema
            )[1]

    def _add_topic(self, topic, type_name, qos, hash_, schema) -> list:
        if self.closed:
            raise BagError(f"{self.path} is already closed")
        if topic in self._topics:
            if self._topics[topic][0] != type_name:
                known = self._topics[topic][0]
                raise BagError(f"topic {topic} is already recorded as {known}, not {type_name}")
            return self._topics[topic]
        if isinstance(qos, str):
            text = qos
            try:
                profiles = [qos_profile_to_dict(p) for p in yaml.safe_load(qos) or []]
            except Exception as err:  # YAMLError, ValueError, KeyError, TypeError
                _LOG.warning("offered_qos_profiles of %s not understood (%s)", topic, err)
                profiles = []
        else:
            profiles = [qos_profile_to_dict(p) for p in qos or []]
            text = yaml_dump(profiles)
        hash_ = type_hash(type_name) if hash_ is None else hash_
        if type_name not in self._schemas:
            if schema is None:
                try:
                    schema = ("ros2msg", message_definition(type_name).text.encode())
                except SchemaError as err:  # rosbag2 too records such a topic, schema empty
                    _LOG.warning(
                        "no message definition for %s, schema left empty: %s", type_name, err
                    )
                    schema = ("unknown", b"")
            self._schemas[type_name] = self._mcap.register_schema(type_name, schema[0], schema[1])
        channel = self._mcap.register_channel(
            topic,
            "cdr",
            self._schemas[type_name],
            {"offered_qos_profiles": text, "topic_type_hash": hash_},
        )
        self._topics[topic] = [type_name, channel, profiles, hash_, 0, 0]
        return self._topics[topic]

    def write(
        self,
        topic: str,
        type_name: str,
        cdr_bytes: bytes,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        sequence: int | None = None,
    ) -> None:
        """Append one CDR message (with its encapsulation header) received at ``log_time_ns``.

        A topic not added yet is added with unknown QoS; ``publish_time_ns`` defaults to the
        log time, ``sequence`` to a per-topic counter from 1.
        """
        with self._lock:
            entry = self._topics.get(topic)
            if entry is None or entry[0] != type_name:
                entry = self._add_topic(topic, type_name, None, None, None)
            if log_time_ns < 0:
                raise BagError(f"negative log time {log_time_ns} on {topic}")
            if publish_time_ns is None or publish_time_ns < 0:
                publish_time_ns = log_time_ns
            if sequence is None:
                entry[5] = sequence = (entry[5] + 1) & 0xFFFFFFFF
            before = self._stream.position
            self._mcap.add_message(entry[1], log_time_ns, cdr_bytes, publish_time_ns, sequence)
            entry[4] += 1
            self.message_count += 1
            self._start = log_time_ns if self._start is None else min(self._start, log_time_ns)
            self._end = log_time_ns if self._end is None else max(self._end, log_time_ns)
            if self._stream.position != before:
                self._chunk_opened = None  # mcap just wrote a full chunk (this message in it)
            elif self._chunk_opened is None:
                self._chunk_opened = time.monotonic()
            else:
                self.flush_if_stale()

    def flush(self) -> None:
        """Close the open chunk and hand everything written so far to the kernel."""
        with self._lock:
            if self.closed:
                raise BagError(f"{self.path} is already closed")
            self._mcap.flush()
            self._chunk_opened = None

    def flush_if_stale(self) -> bool:
        """Close the open chunk if it is older than ``flush_interval``; True if it did."""
        with self._lock:
            opened = self._chunk_opened
            if self.closed or opened is None or self._flush_interval <= 0:
                return False
            if time.monotonic() - opened < self._flush_interval:
                return False
            self.flush()
            return True

    @property
    def topic_counts(self) -> dict[str, int]:
        """Messages written so far, per topic."""
        with self._lock:
            return {name: entry[4] for name, entry in self._topics.items()}

    @property
    def bytes_written(self) -> int:
        """Bytes handed to the kernel so far (the open chunk is not included)."""
        return self._stream.position

    def bag_metadata(self) -> dict[str, Any]:
        """Return the rosbag2 ``BagMetadata`` (version 9) of what was written so far."""
        with self._lock:
            start = _NO_START if self._start is None else self._start
            duration = {"nanoseconds": 0 if self._start is None else self._end - self._start}
            topics = [
                {
                    "topic_metadata": {
                        "name": name,
                        "type": type_name,
                        "serialization_format": "cdr",
                        "offered_qos_profiles": qos,
                        "type_description_hash": hash_,
                    },
                    "message_count": count,
                }
                for name, (type_name, _, qos, hash_, count, _) in self._topics.items()
            ]
            time_range = {
                "starting_time": {"nanoseconds_since_epoch": start},
                "duration": duration,
            }
            return {
                "version": 9,
                "storage_identifier": "mcap",
                "duration": duration,
                "starting_time": time_range["starting_time"],
                "message_count": self.message_count,
                "topics_with_message_count": topics,
                # rosbag2's own (file/message) compression; MCAP chunk compression is not it
                "compression_format": "",
                "compression_mode": "",
                "relative_file_paths": [self.path.name],
                "files": [
                    {"path": self.path.name, **time_range, "message_count": self.message_count}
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

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write an extra MCAP Metadata record (``'rosbag2'`` is written by :meth:`close`)."""
        if name == "rosbag2":
            raise BagError("the 'rosbag2' metadata record is written by close()")
        with self._lock:
            if self.closed:
                raise BagError(f"{self.path} is already closed")
            self._mcap.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def close(self) -> None:
        """Finish the file: last chunk, ``rosbag2`` metadata, summary, footer. Idempotent."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            try:
                self._mcap.flush()
                if self._write_metadata:
                    metadata = {"serialized_metadata": yaml_dump(self.bag_metadata())}
                    self._mcap.add_metadata("rosbag2", metadata)
                self._mcap.finish()
                os.fsync(self._fd)
            finally:
                os.close(self._fd)

    def abort(self) -> None:
        """Close the file without finishing it (leaves a truncated, recoverable file)."""
        with self._lock:
            if not self.closed:
                self.closed = True
                os.close(self._fd)

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
