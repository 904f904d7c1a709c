"""Atomic artifact writing (nothing a user made is lost to a crash mid-write), JSON, texts."""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import math
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from napas_gpt.errors import NapasError


def _file_mode(path: Path) -> int:
    """The mode a new file gets from the umask (0o666 & ~umask), or an existing ``path``'s:
    ``mkstemp`` makes its file 0o600, which would leave a lab's colleagues unable to read it."""
    with contextlib.suppress(OSError):
        return path.stat().st_mode & 0o7777
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


def _writable_target(path: Path) -> None:
    """Create ``path``'s folder; one-line :class:`NapasError` where ``path`` cannot be a file."""
    if path.is_dir():
        raise NapasError(f"{path}: is a folder, not a file to write")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise NapasError(f"{path}: a part of its folder path is a file, not a folder") from None
    except PermissionError:
        raise NapasError(f"{path}: no permission to create its folder") from None
    if not os.access(path.parent, os.W_OK):
        raise NapasError(f"{path}: no permission to write in {path.parent}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` on success.

    The temporary file lives in the same directory so the final ``os.replace`` is atomic
    on POSIX. On any exception the temporary file is removed and ``path`` is untouched.
    The file gets the mode of the file it replaces, or the umask's. A ``path`` that is a
    folder, or whose folder cannot be made, is a one-line :class:`NapasError`.
    """
    path = Path(path)
    _writable_target(path)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.name}.", suffix=path.suffix or ".tmp", dir=path.parent
    )
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with contextlib.suppress(OSError):  # a writer may have replaced the file itself
            os.chmod(tmp_path, _file_mode(path))
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    return atomic_write_text(
        path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n"
    )


def json_safe(value: Any) -> Any:
    """A copy of ``value`` with plain JSON values only: dicts (string keys), lists, str,
    bool, int, finite float, None; non-finite floats -> None, other objects -> ``str``."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if hasattr(value, "item") and getattr(value, "shape", None) == ():  # numpy scalar
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, (str, bool, int, float)):
        return value
    return str(value)


def now_utc() -> str:
    """ISO-8601 UTC time stamp (seconds), for the ``created`` field of artifacts."""
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def first_line(err: BaseException) -> str:
    """``"<type>: <first line of the message>"``, at most 300 characters (error texts)."""
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0].strip() if text else ''}"[:300]


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
