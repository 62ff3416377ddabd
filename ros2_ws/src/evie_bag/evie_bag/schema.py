"""ros2msg schema text: built from installed types as rosbag2 writes it, and field units read
back from it; type hashes of installed types."""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator
from functools import lru_cache
from typing import NamedTuple

from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

from .errors import UnknownMessageTypeError

__all__ = [
    "SEPARATOR",
    "field_units",
    "message_definition",
    "schema_name",
    "split_type_name",
    "type_description_hash",
]

#: The line between a message's text and each dependency's text (exactly 80 '=', as rosbag2).
SEPARATOR = "=" * 80

# pkg/Type or pkg/msg/Type, as rosbag2's message_definition_cache accepts them.
_TYPE_NAME = re.compile(r"^([a-zA-Z][a-zA-Z0-9_]*)/(?:(msg|srv)/)?([a-zA-Z][a-zA-Z0-9_]*)$")

# Field types that name no .msg file. rosbag2's list lacks wstring; it is a builtin too.
_PRIMITIVES = frozenset(
    {
        "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
        "int32", "uint32", "int64", "uint64", "string", "wstring",
    }
)


def split_type_name(type_name: str) -> tuple[str, str, str]:
    """Split ``pkg/msg/Type`` (or ``pkg/Type``) into ``(pkg, namespace, Type)``.

    Raises
    ------
    UnknownMessageTypeError
        If the name is not of that form.
    """
    match = _TYPE_NAME.match(type_name)
    if match is None:
        raise UnknownMessageTypeError(type_name, "not of the form pkg/msg/Type")
    package, namespace, name = match.groups()
    return package, namespace or "msg", name


def schema_name(type_name: str) -> str:
    """The full name ``pkg/msg/Type`` that rosbag2 writes as schema name and topic type."""
    package, namespace, name = split_type_name(type_name)
    return f"{package}/{namespace}/{name}"


def _share_file(type_name: str, extension: str) -> str:
    package, namespace, name = split_type_name(type_name)
    try:
        share = get_package_share_directory(package)
    except PackageNotFoundError:
        raise UnknownMessageTypeError(
            type_name, f"package '{package}' is not installed (not in the ament index)"
        ) from None
    return os.path.join(share, namespace, name + extension)


@lru_cache(maxsize=256)
def _msg_text(type_name: str) -> str:
    path = _share_file(type_name, ".msg")
    try:
        with open(path, encoding="utf-8") as f:
            return f.read()
    except OSError:
        raise UnknownMessageTypeError(type_name, f"no definition file {path}") from None


class _Field(NamedTuple):
    """One field line of a .msg text."""

    base_type: str  # without array or bound suffix: float64, std_msgs/Header, KeyValue
    array: bool  # float64[3], Type[], Type[<=5]
    name: str
    comment: str  # text after the first '#', stripped
    constant: bool  # uint8 OK=0


# A constant: TYPE NAME=VALUE (spaces around '=' allowed).
_CONSTANT = re.compile(r"^\S+\s+\w+\s*=")


def _fields(text: str) -> Iterator[_Field]:
    """The field and constant lines of a .msg text, in order (comment lines drop out)."""
    for line in text.splitlines():
        code, _, comment = line.partition("#")
        tokens = code.split()
        if len(tokens) < 2:
            continue
        # strip array and bound suffixes: float64[3], Type[<=5], string<=10
        base = re.split(r"[\[<]", tokens[0], maxsplit=1)[0]
        yield _Field(base, "[" in tokens[0], tokens[1].split("=", 1)[0], comment.strip(),
                     bool(_CONSTANT.match(code.strip())))


def _dependencies(text: str, package: str) -> list[str]:
    """Non-builtin field types of a .msg text, sorted and unique (rosbag2 keeps a std::set).

    A type without a package (``KeyValue[] values``) belongs to the message's own package.
    Constants (``uint8 OK=0``) have builtin types and drop out.
    """
    found = {
        f.base_type if "/" in f.base_type else f"{package}/{f.base_type}"
        for f in _fields(text)
        if f.base_type not in _PRIMITIVES
    }
    return sorted(found)


@lru_cache(maxsize=256)
def message_definition(type_name: str) -> str:
    """The ``ros2msg`` schema data of a message type, built from the installed .msg files.

    The text is the type's own .msg file, then for each dependency, depth first and each type
    once (the first time it is met)::

        \\n
        ================================================================================\\n
        MSG: std_msgs/Header\\n
        <text of std_msgs/msg/Header.msg>

    with the dependency named as the field spells it (``std_msgs/Header``;
    ``diagnostic_msgs/KeyValue`` for a bare ``KeyValue``). This is what rosbag2's
    ``message_definition_cache`` writes, which rosbags and mcap_ros2 parse.

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Type`` or ``pkg/Type``.

    Raises
    ------
    UnknownMessageTypeError
        If the type, or any type it depends on, is not installed.
    """
    seen: set[str] = set()

    def append(name: str, depth: int) -> str:
        if depth > 50:  # rosbag2's recursion limit; only a cyclic definition gets here
            raise UnknownMessageTypeError(type_name, "definition nests deeper than 50 levels")
        text = _msg_text(name)
        package = split_type_name(name)[0]
        out = text
        for dep in _dependencies(text, package):
            if dep not in seen:
                seen.add(dep)
                out += f"\n{SEPARATOR}\nMSG: {dep}\n" + append(dep, depth + 1)
        return out

    try:
        return append(type_name, 0)
    except UnknownMessageTypeError as err:
        if err.type_name == type_name:
            raise
        raise UnknownMessageTypeError(
            type_name, f"its dependency {err.type_name} cannot be resolved ({err})"
        ) from None


@lru_cache(maxsize=256)
def type_description_hash(type_name: str) -> str:
    """The type's ``RIHS01_...`` hash from the installed ``share/<pkg>/msg/<Type>.json``.

    Returns an empty string if the package has no type description file (as rosbag2 stores an
    unknown hash).

    Raises
    ------
    UnknownMessageTypeError
        If the package is not installed.
    """
    path = _share_file(type_name, ".json")
    full = schema_name(type_name)
    try:
        with open(path, encoding="utf-8") as f:
            hashes = json.load(f).get("type_hashes", [])
    except (OSError, ValueError):
        return ""
    for entry in hashes:
        if entry.get("type_name") == full:
            return str(entry.get("hash_string", ""))
    return ""


# "[m] gap to the surface": the unit is the bracketed word that opens a field's comment.
_UNIT = re.compile(r"^\[([^\]]*)\]")
# A line of '=' alone separates a schema's sections (rosbag2 writes exactly 80).
_SECTION = re.compile(r"^=+\s*$", re.MULTILINE)


def _short_name(type_name: str) -> str:
    """``pkg/Type`` for ``pkg/msg/Type`` or ``pkg/Type``; a malformed name is kept as it is."""
    try:
        package, _, name = split_type_name(type_name)
    except UnknownMessageTypeError:
        return type_name
    return f"{package}/{name}"


def field_units(type_name: str, schema_text: str) -> dict[str, str]:
    """Units of a message's scalar fields, read from the ``# [unit]`` comments of its schema.

    The schema is the ``ros2msg`` text a bag carries (the type's .msg text, then each
    dependency after a line of ``=`` and ``MSG: pkg/Type``, as :func:`message_definition`
    writes it), so no message package needs to be installed. A field line such as
    ``float64 height  # [m] gap to the surface`` gives ``{"height": "m"}``; nested messages
    give dotted names (``header.stamp.sec``), as :func:`evie_bag.read_arrays` names its
    columns. Arrays and constants are not scalar fields and are left out.

    Parameters
    ----------
    type_name : str
        The schema's type, ``pkg/msg/Type``.
    schema_text : str
        The schema data.

    Returns
    -------
    dict of str to str
        Dotted field name to unit, ``""`` where the definition states none (or where a
        nested type's definition is missing from the schema).
    """
    parts = _SECTION.split(schema_text)
    texts = {_short_name(type_name): parts[0]}
    for part in parts[1:]:
        head, _, body = part.lstrip("\n").partition("\n")
        if head.startswith("MSG:"):
            texts.setdefault(_short_name(head[4:].strip()), body)
    units: dict[str, str] = {}

    def walk(name: str, prefix: str, depth: int) -> None:
        text = texts.get(name)
        if text is None or depth > 50:  # missing definition, or a cyclic one
            return
        package = name.split("/", 1)[0]
        for f in _fields(text):
            if f.constant or f.array:
                continue
            dotted = prefix + f.name
            if f.base_type in _PRIMITIVES:
                match = _UNIT.match(f.comment)
                units[dotted] = match.group(1).strip() if match else ""
            else:
                nested = f.base_type if "/" in f.base_type else f"{package}/{f.base_type}"
                walk(_short_name(nested), dotted + ".", depth + 1)

    walk(_short_name(type_name), "", 0)
    return units
