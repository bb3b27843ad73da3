"""Temporary files beside an output, for writes that end with ``os.replace``."""

from __future__ import annotations

import os
import secrets

__all__ = ["open_temp_beside"]


def open_temp_beside(path: str | os.PathLike, folder: str) -> tuple[int, str]:
    """Create a new, empty temporary file in ``folder`` for replacing ``path``.

    Unlike :func:`tempfile.mkstemp` (mode 0600), the file gets the mode a
    plain ``open(path, "w")`` would give (0666 less the umask), so the
    output renamed from it is readable as users expect.

    Returns
    -------
    fd : int
        Open for writing; the caller closes it.
    tmp : str
        The file's path (``folder/.NAME.XXXXXXXXXXXX.tmp``).

    Raises
    ------
    OSError
        If no file can be created there.
    """
    name = os.path.basename(os.fspath(path))
    for _ in range(100):
        tmp = os.path.join(folder, f".{name}.{secrets.token_hex(6)}.tmp")
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"{folder}: no free temporary name for {name}")
