"""ROS 2 message interfaces from their installed files: the ``ros2msg`` definition and the
``RIHS01`` type hash a bag's Schema and Channel records carry (mcap.md items 10-12, 16, cited
as "item N"), and the generated Python class a reader deserializes into.

The ``.msg`` and ``.json`` files come from ``share/<package>/msg/``: the ament index on a
ROS 2 install, else this Python environment's ``share`` (where the message wheels put them).
"""

from __future__ import annotations

import importlib
import json
import re
import sys
from pathlib import Path

# rosbag2's field-type pattern (rosbag2_cpp local_message_definition_source.cpp).
_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_RESOURCE = re.compile(r"^([a-zA-Z][a-zA-Z0-9_]*)/(?:([a-zA-Z][a-zA-Z0-9_]*)/)?([a-zA-Z][a-zA-Z0-9_]*)$")
_PRIMITIVES = frozenset(
    "bool byte char float32 float64 int8 uint8 int16 uint16 int32 uint32 int64 uint64 string".split()
)
_SECTION_RULE = "=" * 80


def share_directory(package: str) -> Path:
    """The ``share/<package>`` directory holding a ROS package's ``msg/`` files.

    Uses the ament index when ``AMENT_PREFIX_PATH`` knows the package, else the
    ``share`` directory of this Python environment (where the message wheels put
    them). Raises ``LookupError`` when neither has it.
    """
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory(package))
    except (ImportError, LookupError, OSError):  # not installed / unknown / no AMENT_PREFIX_PATH
        pass
    candidate = Path(sys.prefix) / "share" / package
    if candidate.is_dir():
        return candidate
    raise LookupError(f"no share directory for ROS package {package!r}")


def _split_resource(name: str) -> tuple[str, str, str]:
    """``pkg/Type`` or ``pkg/msg/Type`` -> (package, interface namespace, type)."""
    match = _RESOURCE.match(name)
    if match is None:
        raise LookupError(f"not a ROS message type name: {name!r}")
    package, namespace, base = match.groups()
    return package, namespace or "msg", base


def _read_msg_file(name: str) -> tuple[str, str]:
    """(verbatim .msg text, package) of a message type, ``LookupError`` if absent."""
    package, namespace, base = _split_resource(name)
    path = share_directory(package) / namespace / f"{base}.msg"
    try:
        return path.read_bytes().decode("utf-8"), package
    except FileNotFoundError:
        raise LookupError(f"no .msg definition for {name!r} at {path}") from None


def _dependencies(text: str, package: str) -> list[str]:
    """Non-primitive field types of one .msg text, as written (relative names get
    the file's package), sorted and unique like rosbag2's ``std::set``."""
    found = set()
    for match in _FIELD_TYPE.finditer(text):
        type_name = match.group(1)
        if type_name in _PRIMITIVES:
            continue
        found.add(type_name if "/" in type_name else f"{package}/{type_name}")
    return sorted(found)


def message_definition(type_name: str) -> str:
    """The complete ``ros2msg`` definition of a type, laid out as rosbag2 does
    (items 11-12): the root .msg text verbatim, then every dependency depth first,
    each once, as ``\\n`` + 80 ``=`` + ``\\nMSG: pkg/Type\\n`` + its .msg text.

    Raises ``LookupError`` when a .msg file cannot be found.
    """
    seen: set[str] = set()

    def expand(name: str) -> str:
        text, package = _read_msg_file(name)
        parts = [text]
        for dependency in _dependencies(text, package):
            if dependency not in seen:
                seen.add(dependency)
                parts.append(f"\n{_SECTION_RULE}\nMSG: {dependency}\n{expand(dependency)}")
        return "".join(parts)

    return expand(type_name)


def type_hash_from_share(type_name: str) -> str:
    """The ``RIHS01_...`` hash of a type from ``share/<pkg>/msg/<Type>.json`` (item 16)."""
    package, namespace, base = _split_resource(type_name)
    path = share_directory(package) / namespace / f"{base}.json"
    try:
        hashes = json.loads(path.read_text(encoding="utf-8"))["type_hashes"]
    except FileNotFoundError:
        raise LookupError(f"no type description for {type_name!r} at {path}") from None
    canonical = f"{package}/{namespace}/{base}"
    for entry in hashes:
        if entry["type_name"] == canonical:
            return str(entry["hash_string"])
    raise LookupError(f"{path} has no hash for {canonical!r}")


def message_class(type_name: str) -> type:
    """The generated Python class of ``pkg/msg/Type`` (imports ``pkg.msg``).
    Raises ``LookupError`` when the package or type is not installed."""
    package, namespace, base = _split_resource(type_name)
    try:
        return getattr(importlib.import_module(f"{package}.{namespace}"), base)
    except (ImportError, AttributeError) as error:
        raise LookupError(f"no Python message class for {type_name!r}: {error}") from None
