"""MAVLink 2 framing that never raises: ``MavCodec`` (encode, and decode with resynchronization after bad or
truncated frames) and the link counters it keeps. The sockets are ``hil.mavlink_io``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from quadrace.extras import import_extra

mavlink2 = import_extra("pymavlink.dialects.v20.common", "flight on PX4 (MAVLink, hil/mavlink_codec.py)")

MAGIC_V1, MAGIC_V2 = 0xFE, 0xFD
HEADER_V1, HEADER_V2, CRC_LEN, SIGNATURE_LEN = 6, 10, 2, 13
MAX_FRAME = HEADER_V2 + 255 + CRC_LEN + SIGNATURE_LEN  # 280 bytes: the longest MAVLink 2 frame



@dataclass
class LinkStats:
    rx_msgs: int = 0
    tx_msgs: int = 0
    rx_bytes: int = 0
    bad_msgs: int = 0  # frames rejected: bad CRC, bad flags, truncated, noise (counted once per resync)
    bad_bytes: int = 0  # bytes skipped while resynchronizing
    # well-formed frames of message ids our dialect does not know (a newer autopilot's messages): skipped whole,
    # counted by id, not as bad; their CRC cannot be checked (no crc_extra), so a frame hiding a valid one is noise
    unknown_msgs: int = 0
    unknown_ids: dict[int, int] = field(default_factory=dict)
    foreign_datagrams: int = 0  # UDP datagrams from a sender other than the locked peer (dropped)
    foreign_senders: list[str] = field(default_factory=list)  # first MAX_FOREIGN of them, "host:port"


MAX_FOREIGN = 16


def _frame_length(buf: bytearray, start: int) -> int | None:
    """Total length of the frame whose magic byte is at ``start``; None if the header is not complete yet."""
    if len(buf) - start < 3:
        return None
    if buf[start] == MAGIC_V2:
        signed = buf[start + 2] & 0x01
        return HEADER_V2 + buf[start + 1] + CRC_LEN + (SIGNATURE_LEN if signed else 0)
    return HEADER_V1 + buf[start + 1] + CRC_LEN


class MavCodec:
    """Stateful MAVLink 2 (and 1) encoder/decoder. ``decode`` never raises: bad bytes are counted and skipped.

    Framing is ours, decoding (CRC, crc_extra, fields) is pymavlink's ``MAVLink.decode``. pymavlink's own stream
    parser drops a whole claimed frame length on a bad CRC and waits for a truncated frame's missing bytes,
    so one bad header before a good frame swallows the good one (and stalls a lockstep peer waiting for it).
    Here a rejected frame costs only its magic byte (scanning resumes at the next byte), and an incomplete
    frame that hides a complete valid frame behind it is abandoned at once.
    """

    def __init__(self, system_id: int, component_id: int):
        self.mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.stats = LinkStats()
        self._buf = bytearray()

    def encode(self, msg: Any) -> bytes:
        self.stats.tx_msgs += 1
        return msg.pack(self.mav)

    def reset(self) -> None:
        """Forget a partial frame (UDP: frames never span datagrams)."""
        if self._buf:
            self.stats.bad_msgs += 1
            self.stats.bad_bytes += len(self._buf)
        self._buf = bytearray()

    def _try(self, start: int, length: int) -> Any | None:
        try:
            if self._buf[start] == MAGIC_V2 and self._buf[start + 2] & ~0x01:
                return None  # unknown incompatibility flag: not a frame we may parse
            msg = self.mav.decode(self._buf[start:start + length])
        except Exception:  # MAVError (CRC, unknown id) or struct errors on crafted payloads
            return None
        if msg is None or isinstance(msg, (mavlink2.MAVLink_bad_data, mavlink2.MAVLink_unknown)):
            return None  # an unknown id has no CRC we can check: treat it as noise, not as a frame
        return msg

    def _unknown_frame(self, start: int, length: int) -> int | None:
        """The message id of a well-formed frame at ``start`` whose id the dialect lacks: it ends at the buffer's
        end or right before another magic byte, and hides no valid frame; None otherwise."""
        buf, end = self._buf, start + length
        if end > len(buf) or (end < len(buf) and buf[end] not in (MAGIC_V1, MAGIC_V2)):
            return None
        if buf[start] == MAGIC_V2:
            if buf[start + 2] & ~0x01:
                return None
            msgid = buf[start + 7] | buf[start + 8] << 8 | buf[start + 9] << 16
        else:
            msgid = buf[start + 5]
        if msgid in mavlink2.mavlink_map:
            return None
        hidden = self._hidden_frame(start)
        return msgid if hidden is None or hidden[0] >= end else None

    def _hidden_frame(self, start: int) -> tuple[int, int, Any] | None:
        """A complete, valid frame that starts after ``start`` (inside an incomplete frame's claimed span)."""
        buf = self._buf
        for pos in range(start + 1, len(buf)):
            if buf[pos] not in (MAGIC_V1, MAGIC_V2):
                continue
            length = _frame_length(buf, pos)
            if length is not None and pos + length <= len(buf):
                msg = self._try(pos, length)
                if msg is not None:
                    return pos, length, msg
        return None

    def decode(self, data: bytes) -> list[Any]:
        """Feed raw bytes; return complete good messages (a partial frame stays buffered for the next call)."""
        self.stats.rx_bytes += len(data)
        self._buf.extend(data)
        buf, pos, out = self._buf, 0, []
        while pos < len(buf):
            if buf[pos] not in (MAGIC_V1, MAGIC_V2):
                nxt = [i for i in (buf.find(MAGIC_V1, pos), buf.find(MAGIC_V2, pos)) if i >= 0]
                skip_to = min(nxt) if nxt else len(buf)
                self.stats.bad_bytes += skip_to - pos
                self.stats.bad_msgs += 1
                pos = skip_to
                continue
            length = _frame_length(buf, pos)
            if length is None or pos + length > len(buf):  # incomplete: wait, unless it hides a good frame
                hidden = self._hidden_frame(pos)
                if hidden is None:
                    break
                hpos, length, msg = hidden
                self.stats.bad_msgs += 1
                self.stats.bad_bytes += hpos - pos
                out.append(msg)
                pos = hpos + length
                continue
            msg = self._try(pos, length)
            unknown = None if msg is not None else self._unknown_frame(pos, length)
            if unknown is not None:
                self.stats.unknown_msgs += 1
                self.stats.unknown_ids[unknown] = self.stats.unknown_ids.get(unknown, 0) + 1
                pos += length
                continue
            if msg is None:  # not a frame after all: drop only the magic byte and rescan
                self.stats.bad_msgs += 1
                self.stats.bad_bytes += 1
                pos += 1
                continue
            out.append(msg)
            pos += length
        del buf[:pos]
        self.stats.rx_msgs += len(out)
        return out
