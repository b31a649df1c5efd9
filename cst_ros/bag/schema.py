"""Message definitions and type hashes of the installed ROS 2 interfaces, for MCAP schemas.

The definitions come from a ``rosbags`` typestore filled from the installed ``.msg`` and
``.srv`` files; ``generate_msgdef`` writes them in rosbag2's ``ros2msg`` layout (the type,
then every dependency once after a line of 80 ``=`` and ``MSG: pkg/Type``). rosidl derives
``_Request``, ``_Response`` and ``_Event`` from each ``.srv`` (service introspection topics
carry ``_Event``); rosbags has no ``.srv`` parser, so the two halves are parsed as ``.msg``
text and ``_Event`` is given rosidl's members. rosbags names service types
``pkg/srv/msg/Name``; the schema text spells them ``pkg/Name`` as rosbag2 does.

Type hashes (``RIHS01_...``) are read from the type-description ``.json`` files rosidl
installs: rosbags' ``hash_rihs01`` matches them for messages but not for service types,
whose ``pkg/srv/msg/`` name enters its hash.
"""

from __future__ import annotations

import json
import os
import re
import sys
from functools import cache
from pathlib import Path
from typing import NamedTuple

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

__all__ = ["MessageDefinition", "SchemaError", "message_definition", "schema_text", "type_hash"]

_NAME = re.compile(r"^([a-zA-Z]\w*)/(?:(msg|srv)/)?([a-zA-Z]\w*)$")
_SRV_NAME = re.compile(r"\b(\w+)/srv/(\w+)\b")
# rosidl maps the .msg type ``char`` to uint8; written so, every decoder agrees (mcap_ros2
# reads ``char`` as a signed byte)
_CHAR = re.compile(r"^(\s*)char(?=[\[\s])", re.M)
_UNREADABLE: dict[str, str] = {}  # type -> why rosbags could not parse its file


class SchemaError(LookupError):
    """A type's definition could not be found or understood."""


class MessageDefinition(NamedTuple):
    """Schema of one type as stored in an MCAP Schema record (name, encoding, text)."""

    type_name: str
    encoding: str
    text: str


def _share_dirs() -> list[Path]:
    # AMENT_PREFIX_PATH first (as ament_index searches), then where the PyPI ROS wheels live.
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    shares = [Path(p) / "share" for p in [*prefixes, sys.prefix, sys.base_prefix]]
    return list(dict.fromkeys(s for s in shares if s.is_dir()))


def _split_name(type_name: str) -> tuple[str, str, str]:
    match = _NAME.match(type_name)
    if match is None:
        raise SchemaError(f"type name {type_name!r} is not of the form 'pkg/msg/Type'")
    package, namespace, name = match.groups()
    return package, namespace or "msg", name


@cache
def typestore() -> Typestore:
    """A rosbags typestore with every message and service type installed here."""
    types: dict = {}

    def add(text: str, parse_as: str, key: str) -> None:
        try:
            parsed = get_types_from_msg(_CHAR.sub(r"\1uint8", text), parse_as)
        except Exception as err:  # rosbags' TypesysError; one bad file must not hide the rest
            _UNREADABLE[key] = f"{type(err).__name__}: {err}"
            return
        for name, fields in parsed.items():
            types[key if name == parse_as else name] = fields

    for share in reversed(_share_dirs()):  # the first prefix wins
        for path in share.glob("*/msg/*.msg"):
            name = f"{path.parent.parent.name}/msg/{path.stem}"
            add(path.read_text(encoding="utf-8"), name, name)
        for path in share.glob("*/srv/*.srv"):
            package, service = path.parent.parent.name, path.stem
            halves = re.split(r"^---$", path.read_text(encoding="utf-8"), maxsplit=1, flags=re.M)
            if len(halves) != 2:
                continue  # not a service definition; rosidl would not have built it either
            request, response = halves
            base = f"{package}/srv/msg/{service}"
            # parsed as pkg/msg/... so that bare field types resolve to pkg/msg/ as in rosidl
            add(request, f"{package}/msg/{service}_Request", f"{base}_Request")
            add(response, f"{package}/msg/{service}_Response", f"{base}_Response")
            event = (  # rosidl_parser.definition.Service.event_message
                "service_msgs/msg/ServiceEventInfo info\n"
                f"{base}_Request[<=1] request\n{base}_Response[<=1] response\n"
            )
            add(event, f"{base}_Event", f"{base}_Event")
    store = get_typestore(Stores.EMPTY)
    store.register(types)
    return store


@cache
def message_definition(type_name: str) -> MessageDefinition:
    """Return the ``ros2msg`` schema of ``pkg/msg/Type`` (or ``pkg/Type``, ``pkg/srv/X_Event``).

    Raises
    ------
    SchemaError
        If the type or one of its dependencies is not installed.
    """
    package, namespace, name = _split_name(type_name)
    store = typestore()
    key = f"{package}/srv/msg/{name}" if namespace == "srv" else f"{package}/msg/{name}"
    if key in _UNREADABLE and key not in store.fielddefs:
        raise SchemaError(
            f"the installed definition of {type_name} is unreadable: {_UNREADABLE[key]}"
        )
    if key not in store.fielddefs:
        raise SchemaError(f"no definition of {type_name} under {[str(s) for s in _share_dirs()]}")
    try:
        text, _md5 = store.generate_msgdef(key, ros_version=2)
    except Exception as err:  # rosbags raises TypesysError/KeyError for a missing dependency
        raise SchemaError(f"cannot build the definition of {type_name}: {err!r}") from None
    return MessageDefinition(
        f"{package}/{namespace}/{name}", "ros2msg", _SRV_NAME.sub(r"\1/\2", text)
    )


def schema_text(type_name: str) -> str:
    """Return just the text of :func:`message_definition`."""
    return message_definition(type_name).text


@cache
def type_hash(type_name: str) -> str:
    """Return the ``RIHS01_...`` hash rosidl built for an installed type, or ``''``."""
    try:
        package, namespace, name = _split_name(type_name)
    except SchemaError:
        return ""
    full = f"{package}/{namespace}/{name}"
    # a derived service type is listed in its service's file
    bases = [name] + [
        name[: -len(s)] for s in ("_Request", "_Response", "_Event") if name.endswith(s)
    ]
    for share in _share_dirs():
        for base in bases:
            path = share / package / namespace / f"{base}.json"
            try:
                hashes = json.loads(path.read_bytes())["type_hashes"]
            except (OSError, ValueError, KeyError):
                continue
            found = [h["hash_string"] for h in hashes if h.get("type_name") == full]
            if found:
                return found[0]
    return ""
