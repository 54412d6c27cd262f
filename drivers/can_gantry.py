"""A two-axis gantry on a CAN bus (python-can, imported lazily).

Frame layout (docs/gantry-can.md, set by the tank config's [gantry] table):
- ``command_id``, host -> gantry, 8 bytes: target x, target y, each a signed 32-bit integer in
  units of ``position_scale_m``, in ``byte_order``;
- ``status_id``, gantry -> host, 8 bytes: encoder x, encoder y, same encoding, sent
  periodically (at least every ``response_timeout_s``).
Settled means: the reported position is within ``settle_tolerance_m`` of the target and did
not change between two consecutive reports.
"""

from __future__ import annotations

import time

import numpy as np

from ..config import GantryConfig
from ..errors import HippolocError


def encode_xy(xy_m, cfg: GantryConfig) -> bytes:
    counts = np.round(np.asarray(xy_m, float) / cfg.position_scale_m).astype(np.int64)
    if np.any(np.abs(counts) >= 2**31):
        raise ValueError("position out of the 32-bit range of the frame")
    return b"".join(int(c).to_bytes(4, cfg.byte_order, signed=True) for c in counts)


def decode_xy(data: bytes, cfg: GantryConfig) -> np.ndarray:
    if len(data) != 8:
        raise ValueError(f"expected 8 data bytes, got {len(data)}")
    return np.array([int.from_bytes(data[0:4], cfg.byte_order, signed=True),
                     int.from_bytes(data[4:8], cfg.byte_order, signed=True)]) * cfg.position_scale_m


class CanGantry:
    """Move, wait until settled, read the encoder."""

    def __init__(self, channel: str, cfg: GantryConfig, bus=None):
        self.cfg = cfg
        self.channel = channel
        if bus is None:
            try:
                import can
            except ImportError:
                raise HippolocError("python-can is not installed: pip install 'hippoloc[can]'") from None
            try:
                bus = can.Bus(interface=cfg.interface, channel=channel, receive_own_messages=False)
            except Exception as exc:  # python-can raises several types for a missing interface
                raise HippolocError(f"cannot open CAN channel {channel!r} ({cfg.interface}): {exc}") from None
        self.bus = bus
        self.last_position: np.ndarray | None = None

    def close(self) -> None:
        self.bus.shutdown()

    def move_to(self, xy_m) -> None:
        import can

        # Reports queue up while the host dwells; drop them so the next ones are fresh.
        while self.bus.recv(timeout=0.0) is not None:
            pass
        self.bus.send(can.Message(arbitration_id=self.cfg.command_id, data=encode_xy(xy_m, self.cfg),
                                  is_extended_id=False))

    def read_position(self) -> np.ndarray:
        """The next encoder report; a gantry silent for ``response_timeout_s`` is an error."""
        deadline = time.monotonic() + self.cfg.response_timeout_s
        while True:
            left = deadline - time.monotonic()
            msg = self.bus.recv(timeout=max(left, 0.0)) if left > 0 else None
            if msg is None:
                raise HippolocError(f"gantry on CAN channel {self.channel!r} stopped answering "
                                    f"(no position report for {self.cfg.response_timeout_s:g} s)")
            if msg.arbitration_id == self.cfg.status_id:
                self.last_position = decode_xy(bytes(msg.data), self.cfg)
                return self.last_position

    def wait_settled(self, target_xy) -> np.ndarray:
        """Wait until the gantry stands within tolerance of the target; return its position."""
        target = np.asarray(target_xy, float)
        deadline = time.monotonic() + self.cfg.settle_timeout_s
        prev = None
        while True:
            pos = self.read_position()
            if prev is not None and np.allclose(pos, prev, atol=self.cfg.position_scale_m) \
                    and np.linalg.norm(pos - target) <= self.cfg.settle_tolerance_m:
                return pos
            if time.monotonic() > deadline:
                off = np.linalg.norm(pos - target)
                raise HippolocError(
                    f"gantry reports ({pos[0]:.4f}, {pos[1]:.4f}) m, target ({target[0]:.4f}, "
                    f"{target[1]:.4f}) m: off by {off * 1000:.1f} mm after "
                    f"{self.cfg.settle_timeout_s:g} s (tolerance {self.cfg.settle_tolerance_m * 1000:g} mm)")
            prev = pos
