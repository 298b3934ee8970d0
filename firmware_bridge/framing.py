"""Wire framing of the bedside protocol (PROTOCOL.md §2): COBS + 0x00 delimiter around <len><seq><type><payload><crc32>.

Pure functions, no I/O. The firmware mirrors this file in `firmware_bridge/unit/proto.py` with the same
constant names and a line-for-line analogue of `check_frame`; the golden vectors keep the two in step.
"""

import struct
import zlib

DELIM = 0x00            # frame delimiter; COBS guarantees it never occurs inside a frame
HEADER_LEN = 3          # LEN, SEQ, TYPE
CRC_LEN = 4             # CRC-32/ISO-HDLC, little-endian
MIN_FRAME = HEADER_LEN + CRC_LEN           # 7: a frame with an empty payload
MAX_FRAME = 64                             # decoded frame, LEN byte to last CRC byte
MAX_PAYLOAD = MAX_FRAME - MIN_FRAME        # 57
MAX_WIRE = MAX_FRAME + 2                   # COBS adds 1 byte (frames < 254 bytes) + the delimiter

# check_frame return convention (Klipper style); the firmware uses the same names.
NEED_MORE = 0
DISCARD = -1

_CRC = struct.Struct("<I")


def crc32(data):
    """CRC-32/ISO-HDLC (poly 0x04C11DB7 reflected, init and xorout 0xFFFFFFFF); check("123456789") = 0xCBF43926."""
    return zlib.crc32(data) & 0xFFFFFFFF


def cobs_encode(data):
    """COBS-encode `data` (shorter than 254 bytes, which every frame is); result has no 0x00 byte."""
    if len(data) >= 254:
        raise ValueError("`data` must be shorter than 254 bytes, got %d" % len(data))
    return b"".join(bytes((len(part) + 1,)) + part for part in bytes(data).split(b"\x00"))


def cobs_decode(enc):
    """Inverse of `cobs_encode`; returns None for a structurally invalid block (0x00 code, overrun)."""
    out = bytearray()
    i, n = 0, len(enc)
    while i < n:
        code = enc[i]
        end = i + code
        # code 0 cannot occur (it is the delimiter); a block running past the frame end means corruption.
        if code == 0 or end > n:
            return None
        out += enc[i + 1:end]
        i = end
        if i < n:
            out.append(0)
    return bytes(out)


def encode_frame(seq, mtype, payload=b""):
    """Wire bytes (COBS-encoded, delimiter-terminated) of one frame."""
    if not 0 <= seq <= 255 or not 0 <= mtype <= 255:
        raise ValueError("`seq` and `mtype` must be 0..255, got %r, %r" % (seq, mtype))
    if len(payload) > MAX_PAYLOAD:
        raise ValueError("`payload` must be at most %d bytes, got %d" % (MAX_PAYLOAD, len(payload)))
    body = bytes((MIN_FRAME + len(payload), seq, mtype)) + bytes(payload)
    return cobs_encode(body + _CRC.pack(crc32(body))) + b"\x00"


def check_frame(buf):
    """Is there a valid frame at the start of `buf`?

    Returns NEED_MORE (0) when no delimiter has arrived yet and the bytes could still be a frame;
    DISCARD (-1) when the bytes up to and including the first 0x00 (all of `buf` if there is none) are
    not a valid frame and must be dropped; otherwise n > 0, the wire length of the valid frame at
    buf[:n] (delimiter included).
    """
    end = buf.find(b"\x00")
    if end < 0:
        return NEED_MORE if len(buf) < MAX_WIRE else DISCARD
    if end == 0 or end > MAX_WIRE - 1:
        return DISCARD
    raw = cobs_decode(buf[:end])
    if raw is None or len(raw) < MIN_FRAME or raw[0] != len(raw):
        return DISCARD
    if _CRC.unpack_from(raw, len(raw) - CRC_LEN)[0] != crc32(raw[:-CRC_LEN]):
        return DISCARD
    return end + 1


def decode_frame(frame):
    """(seq, type, payload) of a frame that `check_frame` accepted (`frame` = buf[:n])."""
    raw = cobs_decode(frame[:-1])
    return raw[1], raw[2], raw[HEADER_LEN:-CRC_LEN]


def discard_length(buf):
    """How many bytes a DISCARD verdict drops: through the first 0x00, or the whole buffer."""
    end = buf.find(b"\x00")
    return len(buf) if end < 0 else end + 1


class FrameReader:
    """Byte-stream -> frames; keeps at most MAX_WIRE bytes of an incomplete frame."""

    def __init__(self):
        self.buf = bytearray()
        self.frames = 0
        self.discarded = 0

    def feed(self, data):
        """Append received bytes; return the list of (seq, type, payload) frames now complete."""
        self.buf += data
        out = []
        while self.buf:
            n = check_frame(self.buf)
            if n == NEED_MORE:
                break
            if n == DISCARD:
                # A lone delimiter (idle fill between frames) is not an error worth counting.
                cut = discard_length(self.buf)
                if cut > 1:
                    self.discarded += 1
                del self.buf[:cut]
                continue
            out.append(decode_frame(bytes(self.buf[:n])))
            self.frames += 1
            del self.buf[:n]
        return out
