"""MATLAB v5 MAT-file bytes written by hand, as MATLAB writes them (for what scipy's
``savemat`` cannot write: MCOS objects such as timeseries and Datasets)."""

from __future__ import annotations

import struct

import numpy as np


def pad(b: bytes) -> bytes:
    return b + b"\0" * (-len(b) % 8)


def elem(mtype: int, data: bytes) -> bytes:
    return struct.pack("<II", mtype, len(data)) + pad(data)


def matrix(body: bytes) -> bytes:
    return struct.pack("<II", 14, len(body)) + body


def flags(cls: int) -> bytes:
    return elem(6, struct.pack("<II", cls, 0))


def mcos(name: str, classname: str) -> bytes:
    """An mxOPAQUE element as MATLAB writes a timeseries / Dataset (MCOS) object: flags, the
    variable name ('' in a struct field), 'MCOS', the class and the object-reference matrix."""
    ref = np.array([0xDD000000, 2, 1, 1, 1, 1], dtype="<u4").tobytes()
    inner = flags(13) + elem(5, struct.pack("<ii", 6, 1)) + elem(1, b"") + elem(6, ref)
    body = flags(17) + elem(1, name.encode()) + elem(1, b"MCOS") + elem(1, classname.encode())
    return matrix(body + matrix(inner))


def double(name: str, a: np.ndarray) -> bytes:
    a = np.asarray(a, dtype="<f8")
    dims = elem(5, struct.pack("<" + "i" * a.ndim, *a.shape))
    return matrix(flags(6) + dims + elem(1, name.encode()) + elem(9, a.tobytes(order="F")))


def struct_(name: str, fields: dict[str, bytes]) -> bytes:
    names = b"".join(k.encode().ljust(32, b"\0") for k in fields)
    body = flags(2) + elem(5, struct.pack("<ii", 1, 1)) + elem(1, name.encode())
    return matrix(
        body + elem(5, struct.pack("<i", 32)) + elem(1, names) + b"".join(fields.values())
    )


def v5_file(path, *elements: bytes):
    header = b"MATLAB 5.0 MAT-file".ljust(116, b" ") + b"\0" * 8 + struct.pack("<H", 0x0100) + b"IM"
    path.write_bytes(header + b"".join(elements))
    return path
