"""Codec cost on the control thread: CAN (:mod:`hal.can`) beside the serial protocol.

``python -m tools.bench_can [--n N]`` prints median and p99 per call (the figures quoted in
``docs/serial-protocol.md``).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import deque
from collections.abc import Callable

import can
import numpy as np

from hal import protocol
from hal.can import CanCodec
from hal.protocol import FLAG_CMD_ARM
from maglev_rt.runtime.stats import percentiles


def _time_us(fn: Callable[[], object], n: int) -> tuple[float, float]:
    """Median and p99 of ``n`` calls of ``fn()`` in us (includes ~0.1 us timer cost)."""
    clock = time.perf_counter_ns
    t_ns = np.empty(n)
    for i in range(n):
        t0 = clock()
        fn()
        t_ns[i] = clock() - t0
    p = percentiles(t_ns * 1e-3)
    return p["p50"], p["p99"]


def bench(n: int = 20000) -> dict[str, tuple[float, float]]:
    """Time the codecs per call: name -> (median us, p99 us).

    CAN: encode a HostCommand, decode a RigSample. Serial (for comparison): encode a
    COMMAND frame, feed one SAMPLE frame to a :class:`hal.protocol.StreamDecoder`.
    """
    codec = CanCodec(1)
    rig_codec = CanCodec(1)
    sample = rig_codec.encode_sample(1234, -0.5, 1.25, 1)
    msg = can.Message(arbitration_id=codec.sample_id, is_extended_id=False, data=sample)
    frame = protocol.encode_sample(1234, 5000, -0.5, 1.25, 1)
    dec = protocol.StreamDecoder()
    tx = can.Message(arbitration_id=codec.command_id, is_extended_id=False, data=bytearray(8))

    def can_encode() -> None:
        tx.data[:] = codec.encode_command(7, 1.234, FLAG_CMD_ARM)

    return {
        "can encode HostCommand": _time_us(can_encode, n),
        "can decode RigSample": _time_us(lambda: codec.decode(
            msg.arbitration_id, msg.data, msg.is_extended_id, msg.is_remote_frame,
            msg.is_error_frame), n),
        "serial encode COMMAND": _time_us(lambda: protocol.encode_command(
            7, 1.234, FLAG_CMD_ARM), n),
        "serial decode SAMPLE": _time_us(lambda: deque(dec.feed(frame), maxlen=0), n),
    }


def main(argv: list[str] | None = None) -> int:
    """``python -m tools.bench_can [--n N]``: print codec cost (median / p99, us)."""
    p = argparse.ArgumentParser(
        prog="python -m tools.bench_can",
        description="Time the rig link's codecs per call, in this process: the CAN frames' "
        "encode and decode (hal.can) and the serial protocol's COMMAND encode and SAMPLE "
        "decode (hal.protocol), median and p99 in us over --n calls each (what a cycle's "
        "read and write spend in the codec, without the bus).",
        epilog="example: python -m tools.bench_can --n 50000")
    p.add_argument("--n", type=int, default=20000, help="calls per measurement (default 20000)")
    args = p.parse_args(argv)
    for name, (med, p99) in bench(args.n).items():
        print(f"{name:26s} median {med:6.2f} us   p99 {p99:6.2f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
