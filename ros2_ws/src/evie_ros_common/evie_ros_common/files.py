"""Reading a small text file that a parameter names, safely (no rclpy): what kind of file it
is and how big, before a single byte is parsed."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from evie_ros_common.errors import FileRefusedError

__all__ = ["check_file", "read_text_file"]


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
    """The text of ``path`` if it is a regular UTF-8 file of at most ``max_bytes``.

    A FIFO (which would block), a device (``/dev/zero`` never ends), a directory or a file
    larger than the limit is refused before it is read.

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
