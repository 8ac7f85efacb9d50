"""A CAN frame as it is on the wire: its exact length in bits and its transmission time (ISO 11898-1 frame formats).

Bits are counted from the frame's real content: identifier, IDE, RTR, FDF/BRS/ESI, DLC and data are laid out as
ISO 11898-1 lays them out, the CRC is computed over them (CRC-15 for Classical CAN), and bit stuffing is counted
on the bits that result:

* Classical frames (base or extended format, data or remote): dynamic stuffing from SOF to the last CRC bit (a
  complementary bit after every 5 equal bits, stuff bits themselves counted in the next run, including the one
  that follows the last CRC bit), then CRC delimiter, ACK slot, ACK delimiter, 7 EOF bits and the 3-bit
  intermission (interframe space) before the next frame may start.
* FD frames: dynamic stuffing from SOF to the last data bit; the CRC field (ISO CRC: the 4-bit stuff count --
  dynamic stuff bits mod 8, Gray-coded, with even parity -- then CRC-17 up to 16 data bytes, CRC-21 above) carries
  fixed stuff bits instead: one before its first bit and one after every 4 of its bits (6 with CRC-17, 7 with
  CRC-21). A stuff condition met at the last data bit is served by that first fixed stuff bit (it is the
  complement of the last data bit already): one bit, not two. The CRC value cannot change an FD frame's length
  (its stuffing is fixed), so it is not computed for the length. 1 ACK bit is counted (a transmitter sees 1).

Times: an FD frame with BRS switches to the data bit rate at the sample point of its BRS bit and back at the
sample point of its CRC delimiter, so the BRS bit lasts ``sp_n Tn + (1 - sp_d) Td`` and the CRC delimiter
``sp_d Td + (1 - sp_n) Tn`` (``sp`` the sample point of each phase, as a fraction of the bit; ``Tn``/``Td`` the
nominal/data bit times). Everything else is whole bits at its phase's rate. With one sample point for both
phases that sums to ``(nominal bits) Tn + (data bits) Td`` with BRS a nominal and the CRC delimiter a data bit.

Lengths include the 3-bit intermission: they are what a frame occupies of the bus, so back-to-back frames of
these lengths are the bus at 100 % load. ``frame_bits`` is the reference (every bit laid out);
``FrameTimer`` is the per-frame path of the timed bus (the same numbers; ``wire_bits_ns`` builds no ``FrameBits``);
``worst_case_bits`` is the longest frame of a data length, for the response-time analysis.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from ecu.errors import AbsHilError

try:  # the Classical count in C (setup.py builds it where a C compiler is found; wire_kernel.c)
    from ._native import wire_kernel as _wire_kernel
except ImportError:  # pragma: no cover - a machine without a C compiler: the Python count, the same numbers
    _wire_kernel = None  # type: ignore[assignment]
if os.environ.get("ABS_HIL_KERNELS") == "python":  # the Python count only (A/B runs)
    _wire_kernel = None  # type: ignore[assignment]

#: which count the timed bus runs per Classical frame: "compiled" (wire_kernel.c) or "python"
KERNEL = "compiled" if _wire_kernel is not None else "python"

#: Data lengths an FD frame can carry, by DLC (0..15); Classical CAN: DLC 0..8 is the length, 9..15 mean 8.
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
FD_DLC_OF_LENGTH = {n: d for d, n in enumerate(FD_LENGTHS)}
CRC15_POLY = 0x4599  # x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1 (ISO 11898-1, Classical CAN)
_TAIL_BITS = 1 + 1 + 1 + 7 + 3  # CRC delimiter, ACK slot, ACK delimiter, EOF, intermission
#: Bits of an FD frame's CRC field with its fixed stuff bits: stuff count 4 + CRC + 1 + ceil((4 + CRC - 1) / 4)
FD_CRC_FIELD_BITS = {17: 4 + 17 + 6, 21: 4 + 21 + 7}


class FrameFormatError(AbsHilError, ValueError):
    """A frame no CAN controller could send (the message says which field and why)."""


@dataclass(frozen=True)
class FrameBits:
    """Length of one frame on the wire. ``nominal_bits + data_bits`` is the whole frame, intermission included;
    with BRS, ``data_bits`` counts the bits after BRS up to the CRC delimiter (both boundary bits counted in
    ``nominal_bits``: their split is in ``FrameTimer``'s times), else 0."""

    nominal_bits: int
    data_bits: int
    stuff_bits: int  # dynamic stuff bits (FD: the ones the stuff count counts); fixed stuff bits are not in it

    @property
    def total_bits(self) -> int:
        return self.nominal_bits + self.data_bits


def crc15(bits: list[int]) -> int:
    """CRC-15/CAN of a bit sequence (MSB first, init 0), as the Classical CAN CRC field carries it."""
    crc = 0
    for b in bits:
        nxt = b ^ (crc >> 14)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= CRC15_POLY
    return crc


def _bits_of(value: int, width: int) -> list[int]:
    return [(value >> (width - 1 - i)) & 1 for i in range(width)]


def data_length(dlc: int, fd: bool) -> int:
    """Bytes a frame of DLC ``dlc`` carries."""
    if not 0 <= dlc <= 15:
        raise FrameFormatError(f"DLC {dlc} is not 0..15")
    return FD_LENGTHS[dlc] if fd else min(dlc, 8)


def check_frame(arbitration_id: int, extended: bool, data_len: int, fd: bool, remote: bool) -> None:
    """Raise ``FrameFormatError`` for a frame no controller sends: an identifier wider than its format, an FD
    remote frame, a data length that is not a DLC's length."""
    if not 0 <= arbitration_id < (1 << (29 if extended else 11)):
        raise FrameFormatError(f"identifier 0x{arbitration_id:X} does not fit {'29' if extended else '11'} bits")
    if fd:
        if remote:
            raise FrameFormatError("CAN FD has no remote frames")
        if data_len not in FD_DLC_OF_LENGTH:
            raise FrameFormatError(f"an FD frame carries {', '.join(map(str, FD_LENGTHS))} bytes, not {data_len}")
    elif not 0 <= data_len <= 8:
        raise FrameFormatError(f"a Classical CAN frame carries 0..8 bytes, not {data_len} (FD needs an FD bus)")


def frame_bits(arbitration_id: int, data: bytes, *, extended: bool = False, fd: bool = False, brs: bool = False,
               esi: bool = False, remote: bool = False, dlc: int | None = None) -> FrameBits:
    """Exact length of a frame on the wire (see module doc). ``dlc``: the DLC field (Classical CAN may send 9..15
    for 8 bytes; a remote frame's DLC is the length it asks for); default: the DLC of ``len(data)``."""
    n = 0 if remote else len(data)
    check_frame(arbitration_id, extended, n, fd, remote)
    if dlc is None:
        dlc = (FD_DLC_OF_LENGTH[n] if fd else n) if not remote else 0
    elif not remote and data_length(dlc, fd) != n:
        raise FrameFormatError(f"DLC {dlc} means {data_length(dlc, fd)} bytes, the frame has {n}")
    elif not 0 <= dlc <= 15:
        raise FrameFormatError(f"DLC {dlc} is not 0..15")
    head = [0]  # SOF (dominant)
    if extended:
        head += _bits_of(arbitration_id >> 18, 11) + [1, 1] + _bits_of(arbitration_id & 0x3FFFF, 18)  # SRR, IDE
    else:
        head += _bits_of(arbitration_id, 11)
    if fd:
        # RRS (dominant); base format: IDE (dominant); FDF (recessive), res (dominant), BRS, ESI
        head += [0] + ([] if extended else [0]) + [1, 0, int(brs)]
        n_arb = len(head)  # up to and including BRS: nominal rate
        head += [int(esi)]
    else:
        # RTR; base format: IDE (dominant), r0; extended: r1, r0
        head += [int(remote)] + ([0, 0] if extended else [0, 0])
        n_arb = len(head)
    head += _bits_of(dlc, 4)
    for byte in bytes(data[:n]):
        head += _bits_of(byte, 8)
    if not fd:
        head += _bits_of(crc15(head), 15)
    stuffed, stuff = _stuff(head, stuff_after_last=not fd)
    if not fd:
        return FrameBits(stuffed + _TAIL_BITS, 0, stuff)
    arb_stuffed = _stuffed_length(head, n_arb)
    crc_field = FD_CRC_FIELD_BITS[17 if n <= 16 else 21]
    if not brs:
        return FrameBits(stuffed + crc_field + _TAIL_BITS, 0, stuff)
    # nominal: arbitration part up to BRS, CRC delimiter onwards; data: after BRS up to the CRC field's end
    data_bits = stuffed - arb_stuffed + crc_field
    return FrameBits(arb_stuffed + _TAIL_BITS, data_bits, stuff)


def worst_case_bits(data_len: int, *, extended: bool = False, fd: bool = False, brs: bool = False) -> FrameBits:
    """Longest ``frame_bits`` of any data frame of ``data_len`` bytes in this format, whatever its identifier,
    ESI and data: the frame layout above with the most dynamic stuff bits its stuffed region can hold.

    A run of 5 equal bits is stuffed and the stuff bit starts the next run, so a region of L bits holds at most
    one stuff bit after its 5th bit and one after every 4 more: floor((L - 1) / 4) when a stuff bit may follow
    its last bit (Classical: SOF..CRC, L = 34 + 8 s with an 11-bit identifier, 54 + 8 s with a 29-bit one; Davis,
    Burns, Bril, Lukkien 2007, eq. 15), floor((L - 2) / 4) when it may not (FD: SOF..data, L = 22 + 8 s or
    41 + 8 s; the fixed stuff bit serves it). With BRS the time also depends on the phase a stuff bit is in:
    ``nominal_bits`` holds the most the arbitration phase can hold (SOF..BRS, a stuff bit after BRS belongs to
    the data phase), ``data_bits`` the rest of the frame's most, so ``BitTiming.frame_ns`` of the result bounds
    every such frame's time (a stuff bit moved to the data phase is shorter, never longer)."""
    fd_len = fd and data_len in FD_DLC_OF_LENGTH
    if not (fd_len or (not fd and 0 <= data_len <= 8)):
        check_frame(0, extended, data_len, fd, False)  # raises, naming what is allowed
    if not fd:
        region = (54 if extended else 34) + 8 * data_len
        stuff = (region - 1) // 4
        return FrameBits(region + stuff + _TAIL_BITS, 0, stuff)
    n_arb = 36 if extended else 17  # SOF..BRS
    region = n_arb + 1 + 4 + 8 * data_len  # ESI, DLC, data
    stuff = (region - 2) // 4
    crc_field = FD_CRC_FIELD_BITS[17 if data_len <= 16 else 21]
    if not brs:
        return FrameBits(region + stuff + crc_field + _TAIL_BITS, 0, stuff)
    arb_stuff = (n_arb - 2) // 4
    return FrameBits(n_arb + arb_stuff + _TAIL_BITS, region - n_arb + stuff - arb_stuff + crc_field, stuff)


def _stuff(bits: list[int], stuff_after_last: bool) -> tuple[int, int]:
    """(length with dynamic stuff bits, stuff bits) of ``bits``; ``stuff_after_last``: a run of 5 ending at the
    last bit is followed by a stuff bit too (Classical CAN's CRC; FD's is replaced by the fixed stuff bit)."""
    run, last, stuff = 0, -1, 0
    for i, b in enumerate(bits):
        if b == last:
            run += 1
        else:
            run, last = 1, b
        if run == 5 and (stuff_after_last or i < len(bits) - 1):
            stuff += 1
            run, last = 1, 1 - b  # the stuff bit starts the next run
    return len(bits) + stuff, stuff


def _stuffed_length(bits: list[int], upto: int) -> int:
    """Stuffed length of the first ``upto`` bits of ``bits`` (a stuff bit after bit ``upto - 1`` is sent
    before the next bit, so it belongs to what follows: not counted)."""
    run, last, stuff = 0, -1, 0
    for i in range(upto):
        b = bits[i]
        if b == last:
            run += 1
        else:
            run, last = 1, b
        if run == 5 and i < upto - 1:
            stuff += 1
            run, last = 1, 1 - b
    return upto + stuff


@dataclass(frozen=True)
class BitTiming:
    """Bit rates and sample points of a bus. ``data_bitrate_bps`` 0: a Classical CAN bus (FD frames refused)."""

    bitrate_bps: int
    data_bitrate_bps: int = 0
    sample_point: float = 0.875  # CiA 601-3's recommendation for the nominal phase
    data_sample_point: float = 0.75

    def __post_init__(self) -> None:
        if self.bitrate_bps <= 0 or self.bitrate_bps > 1_000_000:
            raise ValueError(f"nominal bit rate {self.bitrate_bps} bit/s is not 1..1000000 (ISO 11898-2)")
        if self.data_bitrate_bps < 0 or (self.data_bitrate_bps and self.data_bitrate_bps < self.bitrate_bps):
            raise ValueError(f"data bit rate {self.data_bitrate_bps} bit/s is below the nominal "
                             f"{self.bitrate_bps} bit/s")
        for sp in (self.sample_point, self.data_sample_point):
            if not 0.5 <= sp < 1.0:
                raise ValueError(f"sample point {sp} is not in 0.5..1 (a fraction of the bit)")

    @property
    def fd(self) -> bool:
        return self.data_bitrate_bps > 0

    def frame_ns(self, bits: FrameBits) -> int:
        """Time the frame occupies the bus, in ns (rounded), with the phase convention of the module doc."""
        tn = 1e9 / self.bitrate_bps
        if not bits.data_bits:
            return round(bits.nominal_bits * tn)
        td = 1e9 / (self.data_bitrate_bps or self.bitrate_bps)
        sp_n, sp_d = self.sample_point, self.data_sample_point
        # nominal_bits holds BRS and the CRC delimiter as whole nominal bits; each is split at its sample point
        t = (bits.nominal_bits - 2) * tn + bits.data_bits * td
        t += sp_n * tn + (1 - sp_d) * td  # BRS
        t += sp_d * td + (1 - sp_n) * tn  # CRC delimiter
        return round(t)


# ---------------------------------------------------------------------------------------------- fast path
def _crc15_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 7
        for _ in range(8):
            crc = ((crc << 1) ^ CRC15_POLY) if crc & 0x4000 else (crc << 1)
        table.append(crc & 0x7FFF)
    return tuple(table)


def _stuff_tables() -> tuple[tuple[int, ...], tuple[int, ...]]:
    """For each stuffing state (last bit, run length 1..5 -> index 2 * (run - 1) + last) and byte: the stuff
    bits the byte's 8 bits add and the state after them (a run of 5 at the byte's last bit is stuffed at once:
    the next bit follows in every field these tables are used for)."""
    add, nxt = [], []
    for state in range(10):
        last, run = state & 1, state // 2 + 1
        for byte in range(256):
            r, la, s = run, last, 0
            for i in range(8):
                b = (byte >> (7 - i)) & 1
                if b == la:
                    r += 1
                else:
                    r, la = 1, b
                if r == 5:
                    s += 1
                    r, la = 1, 1 - b
            add.append(s)
            nxt.append(2 * (r - 1) + la)
    return tuple(add), tuple(nxt)


_CRC15_T = _crc15_table()
_STUFF_ADD, _STUFF_NEXT = _stuff_tables()


class FrameTimer:
    """Per-frame wire times of one bus (``BitTiming``), for the send path: the header's bits (everything before
    the data) are laid out once per (identifier, format, DLC) and cached with their CRC and stuffing state; the
    data bytes go through a CRC-15 byte table and a stuffing table. The numbers are ``frame_bits``'s (tested)."""

    def __init__(self, timing: BitTiming) -> None:
        self.timing = timing
        self._head: dict[tuple[int, int, int], tuple[int, int, int, int, int]] = {}
        self._ns_of_bits = [-1] * 161  # ns of a Classical frame by its length in bits (at most 160)
        #: the C count where it is built (it answers None for a frame it does not take: the Python path says why)
        self.native = _wire_kernel is not None

    def bits(self, arbitration_id: int, data: bytes | bytearray, extended: bool, fd: bool, brs: bool,
             esi: bool, remote: bool, dlc: int) -> FrameBits:
        """``frame_bits`` of the frame, faster for the Classical frames a loop sends (FD frames: the reference).
        ``dlc`` is python-can's ``Message.dlc``: a Classical frame's DLC field; an FD frame's is the DLC code of
        its data length (python-can gives an FD frame's length in bytes there)."""
        if fd:
            return frame_bits(arbitration_id, bytes(data), extended=extended, fd=True, brs=brs, esi=esi)
        total, stuffed = self._classic(arbitration_id, data, extended, remote, dlc)
        return FrameBits(total, 0, stuffed)

    def wire_bits_ns(self, arbitration_id: int, data: bytes | bytearray, extended: bool, fd: bool, brs: bool,
                     esi: bool, remote: bool, dlc: int) -> tuple[int, int]:
        """(bits, ns) of the frame on this bus: ``bits``'s numbers without building a ``FrameBits`` for a
        Classical frame (its time comes from a table by length, made at the first frame of each length)."""
        if fd:
            b = frame_bits(arbitration_id, bytes(data), extended=extended, fd=True, brs=brs, esi=esi)
            return b.total_bits, self.timing.frame_ns(b)
        native = _wire_kernel.classic_bits(arbitration_id, extended, remote, dlc, data) if self.native else None
        total = native if native is not None else self._classic(arbitration_id, data, extended, remote, dlc)[0]
        ns = self._ns_of_bits[total]
        if ns < 0:
            ns = self._ns_of_bits[total] = round(total * 1e9 / self.timing.bitrate_bps)
        return total, ns

    def _classic(self, arbitration_id: int, data: bytes | bytearray, extended: bool, remote: bool,
                 dlc: int) -> tuple[int, int]:
        n = 0 if remote else len(data)
        key = (arbitration_id, (1 if extended else 0) | (2 if remote else 0), dlc)
        head = self._head.get(key)
        if head is None:
            head = self._header(arbitration_id, extended, remote, dlc, n)
            self._head[key] = head
        crc, state, stuffed, _, _ = head
        add, nxt, table = _STUFF_ADD, _STUFF_NEXT, _CRC15_T
        for i in range(n):
            byte = data[i]
            crc = ((crc << 8) & 0x7FFF) ^ table[((crc >> 7) ^ byte) & 0xFF]
            idx = state * 256 + byte
            stuffed += add[idx]
            state = nxt[idx]
        # the CRC's 15 bits: its upper 8 through the table, the lower 7 (as the top of a byte) bit by bit
        idx = state * 256 + (crc >> 7)
        stuffed += _STUFF_ADD[idx]
        state = _STUFF_NEXT[idx]
        last, run = state & 1, state // 2 + 1
        for i in range(6, -1, -1):
            b = (crc >> i) & 1
            if b == last:
                run += 1
            else:
                run, last = 1, b
            if run == 5:
                stuffed += 1
                run, last = 1, 1 - b
        return head[3] + 8 * n + 15 + stuffed + _TAIL_BITS, stuffed

    def _header(self, arbitration_id: int, extended: bool, remote: bool, dlc: int,
                n: int) -> tuple[int, int, int, int, int]:
        """(CRC after the header, stuffing state, stuff bits so far, header bits, data bytes) of a Classical
        frame's SOF..DLC."""
        check_frame(arbitration_id, extended, n, False, remote)
        if not 0 <= dlc <= 15 or (not remote and min(dlc, 8) != n):
            raise FrameFormatError(f"DLC {dlc} does not match a Classical frame of {n} bytes")
        head = [0]
        if extended:
            head += _bits_of(arbitration_id >> 18, 11) + [1, 1] + _bits_of(arbitration_id & 0x3FFFF, 18)
        else:
            head += _bits_of(arbitration_id, 11)
        head += [int(remote), 0, 0] + _bits_of(dlc, 4)
        run, last, stuff = 0, -1, 0
        for b in head:
            if b == last:
                run += 1
            else:
                run, last = 1, b
            if run == 5:  # the data or CRC field follows: a run of 5 at the DLC's end is stuffed at once
                stuff += 1
                run, last = 1, 1 - b
        return crc15(head), 2 * (run - 1) + last, stuff, len(head), n

    def frame_ns(self, bits: FrameBits) -> int:
        return self.timing.frame_ns(bits)
