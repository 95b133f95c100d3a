"""PROTOCOL_VERSION (message 300), which pymavlink's dialects (2.4.50) no longer carry, taught to a MAVLink instance.

MAV_CMD_REQUEST_PROTOCOL_VERSION (519) asks every receiver to ACK and then send
PROTOCOL_VERSION: the MAVLink versions it speaks ×100 (version, min_version,
max_version) and the first 8 bytes of the spec's and library's git hashes. The
command is deprecated in favour of MAV_CMD_REQUEST_MESSAGE, and pymavlink 2.4.50
dropped the message, yet ground stations still send the command. This module
defines the message as mavgen would (MAVLink C headers: id 300, length 22,
CRC_EXTRA 217; the fields' wire order is their declared order) and registers it
in the dialect of a connection, so the SITL can send it and a pymavlink ground
station can decode it.
"""

from __future__ import annotations

import struct
import sys

MSG_ID = 300
CRC_EXTRA = 217
_HASH_LEN = 8


def _message_class(dialect):
    """The PROTOCOL_VERSION class for one pymavlink dialect module (each has its own MAVLink_message)."""

    class MAVLink_protocol_version_message(dialect.MAVLink_message):  # noqa: N801  (mavgen's naming)
        id = MSG_ID
        msgname = "PROTOCOL_VERSION"
        fieldnames = ["version", "min_version", "max_version", "spec_version_hash", "library_version_hash"]
        ordered_fieldnames = fieldnames
        fieldtypes = ["uint16_t", "uint16_t", "uint16_t", "uint8_t", "uint8_t"]
        fielddisplays_by_name: dict = {}
        fieldenums_by_name: dict = {}
        fieldunits_by_name: dict = {}
        native_format = bytearray(b"<HHHBB")
        orders = [0, 1, 2, 3, 4]
        lengths = [1, 1, 1, _HASH_LEN, _HASH_LEN]
        array_lengths = [0, 0, 0, _HASH_LEN, _HASH_LEN]
        crc_extra = CRC_EXTRA
        unpacker = struct.Struct(f"<HHH{_HASH_LEN}B{_HASH_LEN}B")
        instance_field = None
        instance_offset = -1

        def __init__(self, version, min_version, max_version, spec_version_hash, library_version_hash):
            dialect.MAVLink_message.__init__(self, MSG_ID, self.msgname)
            self._fieldnames = self.fieldnames
            self._instance_field = None
            self._instance_offset = -1
            self.version, self.min_version, self.max_version = version, min_version, max_version
            self.spec_version_hash = list(spec_version_hash)
            self.library_version_hash = list(library_version_hash)

        def pack(self, mav, force_mavlink1: bool = False) -> bytes:
            payload = self.unpacker.pack(self.version, self.min_version, self.max_version,
                                         *self.spec_version_hash, *self.library_version_hash)  # fmt: skip
            return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)

    return MAVLink_protocol_version_message


def register(mav):
    """Teach the dialect of `mav` (a connection's `.mav`) PROTOCOL_VERSION; returns the message class."""
    dialect = sys.modules[type(mav).__module__]
    known = dialect.mavlink_map.get(MSG_ID)
    if known is None or known.msgname != "PROTOCOL_VERSION":
        known = dialect.mavlink_map[MSG_ID] = _message_class(dialect)
    return known


def send_protocol_version(mav, version: int = 200, min_version: int = 100, max_version: int = 200) -> None:
    """PROTOCOL_VERSION for a MAVLink 2 node that also speaks MAVLink 1 (hashes unknown: zeros)."""
    mav.send(register(mav)(version, min_version, max_version, [0] * _HASH_LEN, [0] * _HASH_LEN))
