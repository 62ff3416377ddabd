"""Reading a small text file that a parameter names, safely (no rclpy): what kind of file it
is and how big, before a single byte is parsed."""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import Any

from evie_ros_common.errors import FileRefusedError

__all__ = ["check_file", "read_text_file", "read_yaml_file"]


def check_file(path: str | os.PathLike[str], max_bytes: int, what: str = "file") -> int:
    """The size of ``path`` [bytes] if it is a regular file of at most ``max_bytes``.

    A FIFO (which would block), a device (``/dev/zero`` never ends), a directory or a file
    larger than the limit is refused before it is opened.

    Raises
    ------
    FileRefusedError
        One line naming ``what``, the path and the reason.
    """
    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        raise FileRefusedError(what, p, f"cannot read: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise FileRefusedError(what, p, "not a regular file")
    if st.st_size > max_bytes:
        raise FileRefusedError(what, p, f"{st.st_size:,} bytes, more than the {max_bytes:,} "
                                        f"a {what} may have")
    return int(st.st_size)


def read_text_file(path: str | os.PathLike[str], max_bytes: int, what: str = "file") -> str:
    """The text of ``path`` if it passes :func:`check_file` and is UTF-8 (read at most
    ``max_bytes + 1`` bytes: a file that grew since the check is refused too).

    Raises
    ------
    FileRefusedError
        One line naming ``what``, the path and the reason.
    """
    p = Path(path)
    check_file(p, max_bytes, what)
    try:
        with open(p, "rb") as fh:
            data = fh.read(max_bytes + 1)
    except OSError as exc:
        raise FileRefusedError(what, p, f"cannot read: {exc.strerror or exc}") from None
    if len(data) > max_bytes:  # it grew since the stat
        raise FileRefusedError(what, p, f"more than the {max_bytes:,} bytes a {what} may have")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FileRefusedError(what, p, f"not UTF-8 text (byte {exc.start})") from None


def read_yaml_file(path: str | os.PathLike[str], max_bytes: int, what: str = "file") -> Any:
    """The YAML document of ``path``, read as :func:`read_text_file` reads a file, with no
    aliases (``*name``: nested aliases expand exponentially, a kilobyte can ask for
    gigabytes), by a safe loader (libyaml's when PyYAML has it).

    Raises
    ------
    FileRefusedError
        The file (see :func:`read_text_file`), an alias, or text that is not YAML; one line.
    """
    import yaml

    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    text = read_text_file(path, max_bytes, what)
    try:
        if any(isinstance(e, yaml.AliasEvent) for e in yaml.parse(text, Loader=loader)):
            raise FileRefusedError(what, Path(path), "YAML aliases (*name) are not allowed")
        return yaml.load(text, Loader=loader)
    except yaml.YAMLError as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise FileRefusedError(what, Path(path), f"not valid YAML: {first[:200]}") from None
