"""CAN frame timing: how many bits a frame takes on the wire (classic and
CAN FD, with worst-case bit stuffing), and how long, at a bitrate. Plain
arithmetic, as python-can keeps its bit timing in a module of its own."""

from __future__ import annotations

from typing import NamedTuple

import can

__all__ = ["CAN_FD_LENGTHS", "FdFrameBits", "fd_frame_bits", "fd_length", "frame_bit_times",
           "frame_bits", "frame_time_ns", "wire_bits"]


CAN_FD_LENGTHS: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
"""The payload sizes a CAN FD frame can carry (its DLC codes 0..15)."""


def frame_bits(data_bytes: int, *, extended: bool = False, worst_case: bool = False) -> int:
    """Bits on the wire for one classic CAN data frame, interframe space included:
    ``g + 8n + 13``, plus ``floor((g + 8n - 1) / 4)`` stuff bits in the worst case
    (Davis et al.), ``g = 34`` for 11-bit ids and ``54`` for 29-bit ids.
    CAN FD frames: :func:`fd_frame_bits`, :func:`frame_bit_times`."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"classic CAN carries 0..8 data bytes, got {data_bytes}")
    g = 54 if extended else 34
    bits = g + 8 * data_bytes + 13
    if worst_case:
        bits += (g + 8 * data_bytes - 1) // 4
    return bits


class FdFrameBits(NamedTuple):
    """The bits of one CAN FD frame, by the rate they go at: ``arbitration``
    at the nominal bitrate, ``data`` at the data bitrate when the frame
    switches bitrate (BRS), else also at the nominal bitrate."""

    arbitration: int
    data: int


def fd_frame_bits(data_bytes: int, *, extended: bool = False, worst_case: bool = False) -> FdFrameBits:
    """Bits on the wire for one CAN FD data frame (ISO 11898-1:2015),
    interframe space included, split by bitrate phase.

    Arbitration phase: ``A + 13`` bits, ``A = 17`` for 11-bit ids (SOF, 11 id
    bits, RRS, IDE, FDF, res, BRS) or ``36`` for 29-bit ids (SOF, 11, SRR, IDE,
    18, RRS, FDF, res, BRS), and 13 = CRC delimiter, ACK slot, ACK delimiter,
    7 EOF, 3 IFS; BRS and the CRC delimiter are counted at the nominal rate,
    the conservative side. Data phase: ESI 1 + DLC 4 + ``8n`` + stuff count 4
    + CRC (17 bits for ``n <= 16``, else 21) + its fixed stuff bits (6 for
    CRC-17, 7 for CRC-21). In the worst case of dynamic bit stuffing (SOF to
    the end of the data field) the arbitration phase gains
    ``floor((A - 1) / 4)`` bits and the data phase
    ``floor((A + 5 + 8n - 1) / 4) - floor((A - 1) / 4)``.

    An 11-bit id, 64-byte frame: 30 + 549 bits, worst case 34 + 678.
    Raises :class:`ValueError` unless ``data_bytes`` is in :data:`CAN_FD_LENGTHS`.
    """
    if data_bytes not in CAN_FD_LENGTHS:
        raise ValueError(f"CAN FD carries {', '.join(map(str, CAN_FD_LENGTHS))} data bytes, "
                         f"got {data_bytes}")
    a = 36 if extended else 17
    crc, fixed_stuff = (17, 6) if data_bytes <= 16 else (21, 7)
    arbitration = a + 13
    data = 1 + 4 + 8 * data_bytes + 4 + crc + fixed_stuff
    if worst_case:
        arbitration_stuff = (a - 1) // 4
        arbitration += arbitration_stuff
        data += (a + 5 + 8 * data_bytes - 1) // 4 - arbitration_stuff
    return FdFrameBits(arbitration, data)


def fd_length(dlc: int) -> int:
    """The CAN FD payload size that carries ``dlc`` bytes: the next size in
    :data:`CAN_FD_LENGTHS` (a driver pads a 10-byte payload to 12), at most 64."""
    for size in CAN_FD_LENGTHS:
        if size >= dlc:
            return size
    return 64


def _check_rates(bitrate: int | None, data_bitrate: int | None) -> None:
    if bitrate is not None and bitrate <= 0:
        raise ValueError(f"expected a bitrate > 0, got {bitrate}")
    if data_bitrate is not None:
        if data_bitrate <= 0:
            raise ValueError(f"expected a data bitrate > 0, got {data_bitrate}")
        if bitrate is None:
            raise ValueError("a data bitrate needs the (nominal) bitrate beside it")


def frame_bit_times(data_bytes: int, *, extended: bool = False, worst_case: bool = False,
                    fd: bool = False, bitrate: int | None = None,
                    data_bitrate: int | None = None) -> float:
    """Length of one data frame in nominal bit times (bits at ``bitrate``),
    interframe space included: what a frame costs of a bus's time, in the
    unit of the bus budget's bits/s.

    A classic frame is :func:`frame_bits`. A CAN FD frame (``fd``) is
    ``arbitration + data * bitrate / data_bitrate`` (:func:`fd_frame_bits`)
    when it switches bitrate (``data_bitrate`` given, with ``bitrate``), else
    ``arbitration + data``. At 1 / 5 Mbit/s an 11-bit id, 64-byte frame is
    ``30 + 549 / 5 = 139.8`` (worst case ``34 + 678 / 5 = 169.6``).
    """
    if not fd:
        return frame_bits(data_bytes, extended=extended, worst_case=worst_case)
    _check_rates(bitrate, data_bitrate)
    arbitration, data = fd_frame_bits(data_bytes, extended=extended, worst_case=worst_case)
    if data_bitrate is None or bitrate is None:
        return arbitration + data
    # one division of integers: correctly rounded (139.8, not 139.79999999999998)
    return (arbitration * data_bitrate + data * bitrate) / data_bitrate


def frame_time_ns(data_bytes: int, *, bitrate: int, extended: bool = False, worst_case: bool = False,
                  fd: bool = False, data_bitrate: int | None = None) -> float:
    """Wire time of one data frame in nanoseconds, interframe space included,
    at ``bitrate`` bit/s; a CAN FD frame (``fd``) that switches bitrate sends
    its data phase at ``data_bitrate`` (see :func:`fd_frame_bits`). An 11-bit
    id, 64-byte FD frame at 1 / 5 Mbit/s takes 30 + 109.8 = 139.8 µs."""
    _check_rates(bitrate, data_bitrate)
    if not fd:
        return frame_bits(data_bytes, extended=extended, worst_case=worst_case) * 10**9 / bitrate
    arbitration, data = fd_frame_bits(data_bytes, extended=extended, worst_case=worst_case)
    data_rate = bitrate if data_bitrate is None else data_bitrate
    return (arbitration * data_rate + data * bitrate) * 10**9 / (bitrate * data_rate)


def wire_bits(msg: can.Message, bitrate: int | None = None, data_bitrate: int | None = None) -> float:
    """Nominal bit times of a sent or received frame (:func:`frame_bit_times`):
    an FD frame by its padded payload size, its data phase at ``data_bitrate``
    if it switches bitrate and the bus has one."""
    # a remote frame's DLC asks for data; the frame itself carries none
    if msg.is_remote_frame or msg.is_error_frame:
        return frame_bits(0, extended=msg.is_extended_id)
    if msg.is_fd:
        switch = msg.bitrate_switch and data_bitrate is not None and bitrate is not None
        return frame_bit_times(fd_length(msg.dlc), extended=msg.is_extended_id, fd=True,
                               bitrate=bitrate, data_bitrate=data_bitrate if switch else None)
    return frame_bits(min(msg.dlc, 8), extended=msg.is_extended_id)
