"""Publishing shared by the serial and I²C IMU devices: frame (mounting) handling, last sample, waiters."""

from __future__ import annotations

import asyncio
import time
from typing import Any, Optional, Tuple

import msgspec

from algos.imu import rpy_matrix
from runtime.devices.base import DeviceContext
from runtime.messages import ImuSample

from .config import Rpy

def _mount_matrix(rpy: Rpy) -> Optional[Tuple[Tuple[float, ...], ...]]:
    if not any(abs(v) > 0 for v in rpy):
        return None
    m = rpy_matrix(*rpy)
    return tuple(tuple(float(x) for x in row) for row in m)


def _rot(r: Tuple[Tuple[float, ...], ...], v: Tuple[float, float, float]) -> Tuple[float, float, float]:
    return (
        r[0][0] * v[0] + r[0][1] * v[1] + r[0][2] * v[2],
        r[1][0] * v[0] + r[1][1] * v[1] + r[1][2] * v[2],
        r[2][0] * v[0] + r[2][1] * v[1] + r[2][2] * v[2],
    )


class _Publisher:
    """Publishing common to the serial and I²C devices: frame handling, last sample, waiters."""

    def __init__(self, ctx: DeviceContext, cfg: Any) -> None:
        self.ctx = ctx
        self.frame_id = cfg.frame
        self.r = _mount_matrix(cfg.mounting_rpy) if cfg.frame == "base_link" else None
        self.last: Optional[ImuSample] = None
        self.published = 0

    def publish(self, s: ImuSample) -> None:
        if self.r is not None:
            s = msgspec.structs.replace(s, accel=_rot(self.r, s.accel), gyro=_rot(self.r, s.gyro))
        self.last = s
        self.published += 1
        self.ctx.publish("imu", s)

    async def wait_sample(self, after: float, pred: Any = None, timeout: float = 1.0) -> Optional[ImuSample]:
        """The first sample received after host time ``after`` that satisfies ``pred`` (or None)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            s = self.last
            if s is not None and s.recv > after and (pred is None or pred(s)):
                return s
            await asyncio.sleep(0.01)
        return None

