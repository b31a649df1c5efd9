"""Message schemas for MCAP bags, built the way rosbag2 builds them.

rosbag2 (``rosbag2_cpp/message_definitions/local_message_definition_source.cpp``)
stores, per type, the ``.msg`` text of the type followed, for every
dependency, by ``"\\n" + "=" * 80 + "\\nMSG: <dep>\\n" + <dep .msg text>``.
Dependencies are found with a regular expression over the raw ``.msg`` text,
kept in a sorted set per file, expanded depth first and de-duplicated over the
whole definition; the ``<dep>`` label is the name exactly as written in the
field (``std_msgs/Header``, or ``<pkg>/<Type>`` for a bare ``Type``).  When a
``.msg`` (or any dependency's ``.msg``) is missing, rosbag2 falls back to the
same construction over ``.idl`` files, labelled ``IDL:`` and encoded
``ros2idl``; this module does the same.

rosbag2 finds no ``.msg`` for the service and action types that rosidl
derives (``pkg/srv/Name_Request``, ``_Response``, ``_Event``, action goal,
result, feedback and their services) and leaves their schema empty.  Those
types are what service introspection (``<service>/_service_event``) and action
topics carry, so here they are rebuilt as ``ros2msg`` text from the ``.srv`` /
``.action`` file and from the member lists rosidl uses
(``rosidl_parser.definition.Service`` / ``Action``); every other reader of the
``ros2msg`` encoding (Foxglove, ``mcap_ros2``) can then decode them.

Type hashes (``RIHS01_<sha256>``) come from the type-description ``.json``
files that rosidl installs next to each interface.  They are the hashes the
typesupport libraries were built with, so they equal what a publisher of the
locally installed type announces on the graph; the recorder still prefers the
hash it reads from the graph (``topic_type_hash``), as rosbag2 does, because
that is the hash of the type the publisher actually uses.
"""

from __future__ import annotations

import json
import os
import re
import sys
from dataclasses import dataclass
from functools import cache
from pathlib import Path

__all__ = [
    "MessageDefinition",
    "SchemaError",
    "SEPARATOR",
    "interface_file",
    "message_definition",
    "normalize_type_name",
    "schema_text",
    "share_dirs",
    "type_hash",
]

#: The 80-character line rosbag2 puts between the definitions of a schema.
SEPARATOR = "=" * 80

# rosbag2's MSG_FIELD_TYPE_REGEX: the first word of every line that is followed
# by whitespace (an optional ``[...]`` array suffix is skipped).  It runs over
# the raw text, comments included, exactly like the C++ std::regex does.
_MSG_FIELD_TYPE_RE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
# rosbag2's IDL_FIELD_TYPE_REGEX: ``#include <pkg/msg/Type.idl>`` lines.
_IDL_INCLUDE_RE = re.compile(r'(?:^|\n)#include\s+(?:"|<)([a-zA-Z0-9_/]+)\.idl(?:"|>)')
# rosbag2's PRIMITIVE_TYPES (note: no ``wstring``; rosbag2 then falls back to IDL).
_PRIMITIVES = frozenset(
    {
        "bool",
        "byte",
        "char",
        "float32",
        "float64",
        "int8",
        "uint8",
        "int16",
        "uint16",
        "int32",
        "uint32",
        "int64",
        "uint64",
        "string",
    }
)
_ROS_NAME = r"[a-zA-Z][a-zA-Z0-9_]*"
_TWO_PART_RE = re.compile(rf"^({_ROS_NAME})/({_ROS_NAME})$")
_THREE_PART_RE = re.compile(rf"^({_ROS_NAME})/({_ROS_NAME})/({_ROS_NAME})$")
# rosbag2's ROSBAG2_CPP_LOCAL_MESSAGE_DEFINITION_SOURCE_MAX_RECURSION_DEPTH.
_MAX_DEPTH = 50

# Suffixes of the types rosidl derives from a .srv / .action file (rosidl_parser.definition).
_SERVICE_SUFFIXES = ("_Request", "_Response", "_Event")
_ACTION_SUFFIXES = (
    "_SendGoal_Request",
    "_SendGoal_Response",
    "_SendGoal_Event",
    "_GetResult_Request",
    "_GetResult_Response",
    "_GetResult_Event",
    "_FeedbackMessage",
    "_Goal",
    "_Result",
    "_Feedback",
)


class SchemaError(LookupError):
    """A type's definition could not be found or understood."""


@dataclass(frozen=True)
class MessageDefinition:
    """Schema of one type as stored in an MCAP Schema record.

    Attributes
    ----------
    type_name : str
        Full type name, e.g. ``'sensor_msgs/msg/JointState'`` (the schema name).
    encoding : str
        ``'ros2msg'`` or ``'ros2idl'``.
    text : str
        Concatenated definition text (the schema data, UTF-8).
    """

    type_name: str
    encoding: str
    text: str


def share_dirs() -> list[Path]:
    """Return the ``share`` directories searched for interface files.

    ``AMENT_PREFIX_PATH`` entries come first (as ament_index would search
    them), then the running interpreter's prefix, where the PyPI ROS wheels
    install their ``share/<pkg>`` trees.
    """
    prefixes: list[str] = []
    for entry in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if entry:
            prefixes.append(entry)
    prefixes.extend([sys.prefix, sys.base_prefix])
    seen: set[Path] = set()
    out: list[Path] = []
    for prefix in prefixes:
        share = Path(prefix) / "share"
        if share.is_dir() and share not in seen:
            seen.add(share)
            out.append(share)
    return out


@cache
def _package_share(package: str) -> Path | None:
    for share in share_dirs():
        candidate = share / package
        if candidate.is_dir():
            return candidate
    return None


def interface_file(package: str, namespace: str, name: str, ext: str) -> Path | None:
    """Return ``share/<package>/<namespace>/<name>.<ext>`` if it is installed."""
    share = _package_share(package)
    if share is None:
        return None
    path = share / namespace / f"{name}.{ext}"
    return path if path.is_file() else None


def _read_text(path: Path) -> str:
    # Bytes as installed: rosbag2 copies the file unmodified (no newline translation).
    return path.read_bytes().decode("utf-8")


def normalize_type_name(type_name: str) -> str:
    """Return the three-part form of a type name (``pkg/Type`` -> ``pkg/msg/Type``).

    Raises
    ------
    SchemaError
        If the name is neither ``pkg/Type`` nor ``pkg/namespace/Type``.
    """
    match = _THREE_PART_RE.match(type_name)
    if match:
        return type_name
    match = _TWO_PART_RE.match(type_name)
    if match:
        return f"{match.group(1)}/msg/{match.group(2)}"
    raise SchemaError(f"type name {type_name!r} is not of the form 'pkg/msg/Type'")


def _split_name(type_name: str) -> tuple[str, str | None, str]:
    """Split ``pkg/ns/Type`` or ``pkg/Type`` into (pkg, ns or None, Type)."""
    match = _THREE_PART_RE.match(type_name)
    if match:
        return match.group(1), match.group(2), match.group(3)
    match = _TWO_PART_RE.match(type_name)
    if match:
        return match.group(1), None, match.group(2)
    raise SchemaError(f"type name {type_name!r} is not of the form 'pkg/msg/Type'")


def _split_sections(text: str, count: int) -> list[str]:
    """Split .srv/.action text on lines that are exactly ``---`` (as rosidl_adapter does)."""
    lines = text.splitlines()
    cuts = [i for i, line in enumerate(lines) if line == "---"]
    if len(cuts) != count - 1:
        raise SchemaError(f'expected {count - 1} "---" separator line(s), found {len(cuts)}')
    sections = []
    start = 0
    for cut in cuts + [len(lines)]:
        sections.append("\n".join(lines[start:cut]) + "\n")
        start = cut + 1
    return sections


def _event_text(package: str, service: str) -> str:
    # rosidl_parser.definition.Service.event_message
    return (
        "service_msgs/ServiceEventInfo info\n"
        f"{package}/{service}_Request[<=1] request\n"
        f"{package}/{service}_Response[<=1] response\n"
    )


def _derived_text(package: str, namespace: str | None, name: str) -> str | None:
    """Return .msg-style text for a type rosidl derives from a .srv or .action file."""
    namespaces = [namespace] if namespace else ["srv", "action"]
    if "action" in namespaces:
        for suffix in _ACTION_SUFFIXES:
            if not name.endswith(suffix) or len(name) == len(suffix):
                continue
            action = name[: -len(suffix)]
            path = interface_file(package, "action", action, "action")
            if path is None:
                continue
            goal, result, feedback = _split_sections(_read_text(path), 3)
            uuid = "unique_identifier_msgs/UUID goal_id\n"
            # Member lists of rosidl_parser.definition.Action.
            texts = {
                "_Goal": goal,
                "_Result": result,
                "_Feedback": feedback,
                "_SendGoal_Request": f"{uuid}{package}/{action}_Goal goal\n",
                "_SendGoal_Response": "bool accepted\nbuiltin_interfaces/Time stamp\n",
                "_SendGoal_Event": _event_text(package, f"{action}_SendGoal"),
                "_GetResult_Request": uuid,
                "_GetResult_Response": f"int8 status\n{package}/{action}_Result result\n",
                "_GetResult_Event": _event_text(package, f"{action}_GetResult"),
                "_FeedbackMessage": f"{uuid}{package}/{action}_Feedback feedback\n",
            }
            return texts[suffix]
    if "srv" in namespaces:
        for suffix in _SERVICE_SUFFIXES:
            if not name.endswith(suffix) or len(name) == len(suffix):
                continue
            service = name[: -len(suffix)]
            path = interface_file(package, "srv", service, "srv")
            if path is None:
                continue
            if suffix == "_Event":
                return _event_text(package, service)
            request, response = _split_sections(_read_text(path), 2)
            return request if suffix == "_Request" else response
    return None


class _NotFound(Exception):
    """A definition file is missing (rosbag2's DefinitionNotFoundError)."""


@cache
def _load_msg(type_name: str) -> tuple[str, tuple[str, ...]]:
    """Return (text, sorted dependency names) of a type in .msg form."""
    package, namespace, name = _split_name(type_name)
    text: str | None = None
    path = interface_file(package, namespace or "msg", name, "msg")
    if path is not None:
        text = _read_text(path)
    else:
        text = _derived_text(package, namespace, name)
    if text is None:
        raise _NotFound(type_name)
    deps = set()
    for match in _MSG_FIELD_TYPE_RE.finditer(text):
        dep = match.group(1)
        if dep in _PRIMITIVES:
            continue
        deps.add(dep if "/" in dep else f"{package}/{dep}")
    return text, tuple(sorted(deps))


@cache
def _load_idl(type_name: str) -> tuple[str, tuple[str, ...]]:
    """Return (text, sorted dependency names) of a type in .idl form."""
    package, namespace, name = _split_name(type_name)
    path = interface_file(package, namespace or "msg", name, "idl")
    if path is None:
        raise _NotFound(type_name)
    text = _read_text(path)
    deps = {m.group(1) for m in _IDL_INCLUDE_RE.finditer(text)}
    return text, tuple(sorted(deps))


def _full_text(root: str, fmt: str) -> str:
    """Concatenate root and dependency texts depth first (rosbag2's append_recursive)."""
    load = _load_msg if fmt == "MSG" else _load_idl
    seen: set[str] = set()

    def append(type_name: str, depth: int) -> str:
        if depth <= 0:
            raise SchemaError(f"reached max recursion depth resolving definition of {root}")
        try:
            text, deps = load(type_name)
        except SchemaError as err:
            raise _NotFound(type_name) from err
        result = text
        for dep in deps:
            if dep not in seen:
                seen.add(dep)
                result += f"\n{SEPARATOR}\n{fmt}: {dep}\n" + append(dep, depth - 1)
        return result

    return append(root, _MAX_DEPTH)


@cache
def message_definition(type_name: str) -> MessageDefinition:
    """Return the schema rosbag2 would store for ``type_name``.

    Parameters
    ----------
    type_name : str
        ``'pkg/msg/Type'`` (or ``'pkg/Type'``), or a service/action derived
        type such as ``'std_srvs/srv/SetBool_Event'``.

    Returns
    -------
    MessageDefinition
        ``ros2msg`` text when the ``.msg`` (or ``.srv`` / ``.action``) files
        of the type and all its dependencies are installed, else ``ros2idl``
        text built from the ``.idl`` files.

    Raises
    ------
    SchemaError
        If neither form can be built from the installed files.
    """
    full = normalize_type_name(type_name)
    try:
        return MessageDefinition(full, "ros2msg", _full_text(full, "MSG"))
    except _NotFound as missing_msg:
        try:
            text = f"{SEPARATOR}\nIDL: {full}\n" + _full_text(full, "IDL")
        except _NotFound as missing_idl:
            raise SchemaError(
                f"no definition found for {full}: {missing_msg.args[0]} has no .msg and "
                f"{missing_idl.args[0]} has no .idl under any of "
                f"{[str(s) for s in share_dirs()]}"
            ) from None
        return MessageDefinition(full, "ros2idl", text)


def schema_text(type_name: str) -> str:
    """Return just the schema text of :func:`message_definition`."""
    return message_definition(type_name).text


@cache
def _hashes_in(path: Path) -> dict[str, str]:
    with open(path, "rb") as handle:
        doc = json.load(handle)
    return {entry["type_name"]: entry["hash_string"] for entry in doc.get("type_hashes", [])}


def type_hash(type_name: str) -> str:
    """Return the ``RIHS01_...`` hash of an installed type, or ``''`` if unknown.

    The hash is read from the type-description ``.json`` that rosidl
    generated at build time for the interface (``.msg``, ``.srv`` or
    ``.action``) the type comes from; derived service/action types are listed
    in their interface's file.
    """
    try:
        full = normalize_type_name(type_name)
    except SchemaError:
        return ""
    package, namespace, name = _split_name(full)
    candidates = [name]
    suffixes = _ACTION_SUFFIXES if namespace == "action" else _SERVICE_SUFFIXES
    for suffix in suffixes:
        if name.endswith(suffix) and len(name) > len(suffix):
            candidates.append(name[: -len(suffix)])
    for base in candidates:
        path = interface_file(package, namespace, base, "json")
        if path is None:
            continue
        try:
            found = _hashes_in(path).get(full)
        except (OSError, ValueError, KeyError):
            continue
        if found:
            return found
    return ""
