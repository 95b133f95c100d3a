"""A little-endian CDR writer for the few field kinds the two map messages use.

ROS 2 serialises messages as classic CDR (OMG CDR, as Fast-CDR's DDS_CDR
mode writes it): a 4-byte encapsulation header, then each primitive aligned
to its own size counted from the end of that header, strings as a uint32
length that counts the NUL and the bytes with the NUL, sequences as a uint32
count and the elements. A writer of our own, not rosbags' `serialize_cdr`:
two fixed types do not need a runtime dependency, and the large arrays (the
grid, the points) go in as one numpy buffer each. The tests decode with
rosbags, an independent reader.
"""

from __future__ import annotations

import struct

import numpy as np

CDR_LE = b"\x00\x01\x00\x00"  # encapsulation: plain CDR, little endian, no options


class CdrWriter:
    """Appends fields in order; `bytes()` is the message with its encapsulation header."""

    def __init__(self) -> None:
        self._parts: list[bytes] = [CDR_LE]
        self._offset = 0  # from the end of the header, where alignment counts from

    def _align(self, size: int) -> None:
        pad = -self._offset % size
        if pad:
            self._parts.append(b"\x00" * pad)
            self._offset += pad

    def _put(self, fmt: str, value: float | int | bool) -> CdrWriter:
        size = struct.calcsize(fmt)
        self._align(size)
        self._parts.append(struct.pack("<" + fmt, value))
        self._offset += size
        return self

    def int32(self, value: int) -> CdrWriter:
        return self._put("i", value)

    def uint32(self, value: int) -> CdrWriter:
        return self._put("I", value)

    def uint8(self, value: int) -> CdrWriter:
        return self._put("B", value)

    def boolean(self, value: bool) -> CdrWriter:
        return self._put("?", value)

    def float32(self, value: float) -> CdrWriter:
        return self._put("f", value)

    def float64(self, value: float) -> CdrWriter:
        return self._put("d", value)

    def string(self, text: str) -> CdrWriter:
        raw = text.encode("utf-8") + b"\x00"
        self.uint32(len(raw))
        self._parts.append(raw)
        self._offset += len(raw)
        return self

    def sequence_length(self, count: int) -> CdrWriter:
        """The count before a sequence of structs, whose fields then follow one by one."""
        return self.uint32(count)

    def byte_sequence(self, values: np.ndarray) -> CdrWriter:
        """A sequence of int8 or uint8 (grid cells, packed points): the count, then the bytes as they are."""
        array = np.ascontiguousarray(values)
        if array.dtype.itemsize != 1:
            raise ValueError(f"a byte sequence holds 1-byte elements, got {array.dtype}")
        self.uint32(array.size)
        self._parts.append(array.tobytes())
        self._offset += array.size
        return self

    def bytes(self) -> bytes:
        return b"".join(self._parts)
