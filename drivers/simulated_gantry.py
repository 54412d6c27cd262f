"""A simulated CAN gantry for tests and rehearsals: it speaks the frame layout of
drivers/can_gantry.py on a python-can bus (the in-process ``virtual`` interface by default),
moving toward each commanded target at a constant speed and reporting its encoder position
at a fixed rate.

Faults for tests: ``stop_after_moves`` (stops answering after that many move commands) and
``offset_m`` (settles that far off every target in x).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from ..config import GantryConfig
from .can_gantry import decode_xy, encode_xy


class SimulatedGantry:
    def __init__(self, channel: str, cfg: GantryConfig, speed_m_per_s: float = 4.0,
                 report_hz: float = 50.0, start_xy=(0.0, 0.0), stop_after_moves: int | None = None,
                 offset_m: float = 0.0, interface: str = "virtual"):
        import can

        self.cfg = cfg
        self.bus = can.Bus(interface=interface, channel=channel, receive_own_messages=False)
        self.speed = speed_m_per_s
        self.period = 1.0 / report_hz
        self.pos = np.asarray(start_xy, float)
        self.target = self.pos.copy()
        self.moves = 0
        self.stop_after_moves = stop_after_moves
        self.offset = offset_m
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="simulated-gantry", daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self.stop()

    def start(self) -> "SimulatedGantry":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2)
        self.bus.shutdown()

    def _run(self) -> None:
        import can

        last = time.monotonic()
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=self.period)
            if msg is not None and msg.arbitration_id == self.cfg.command_id:
                self.target = decode_xy(bytes(msg.data), self.cfg) + [self.offset, 0.0]
                self.moves += 1
            now = time.monotonic()
            step = self.target - self.pos
            dist = np.linalg.norm(step)
            travel = self.speed * (now - last)
            self.pos = self.target.copy() if dist <= travel else self.pos + step / dist * travel
            last = now
            if self.stop_after_moves is not None and self.moves > self.stop_after_moves:
                continue   # silent: the fault under test
            self.bus.send(can.Message(arbitration_id=self.cfg.status_id,
                                      data=encode_xy(self.pos, self.cfg), is_extended_id=False))
