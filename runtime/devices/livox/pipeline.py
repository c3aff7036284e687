"""The data path shared by live and replay: a received data packet -> recorder tap, codec, bus.
"""

from __future__ import annotations

from typing import Any, List, Optional

from drivers import livox as codec
from runtime.devices.base import DeviceContext
from runtime.messages import ImuSample, PointCloud

from .config import LivoxConfig

# -- data pipeline (shared by live and replay) -------------------------------------------------------


def _make_decoder(ctx: DeviceContext) -> codec.LivoxDecoder:
    cfg: LivoxConfig = ctx.config  # type: ignore[assignment]
    return codec.LivoxDecoder(
        ctx.name,
        frame_period=cfg.frame_period,
        reorder_window=cfg.reorder_window,
        mount=codec.Mount(tuple(cfg.mount_xyz), tuple(cfg.mount_rpy)),  # type: ignore[arg-type]
        frame_id=cfg.frame_id,
        imu_frame_id=cfg.frame_id,
        check_crc=cfg.check_crc,
    )


class Pipeline:
    """``feed(data, recv, source)``: a received data packet -> recorder tap, codec, bus."""

    def __init__(self, ctx: DeviceContext) -> None:
        cfg: LivoxConfig = ctx.config  # type: ignore[assignment]
        self.ctx = ctx
        self.decoder = _make_decoder(ctx)
        self.cloud_topic = cfg.cloud_topic
        self.imu_topic = cfg.imu_topic
        self.publish_imu = cfg.imu
        self.device_ip: Optional[str] = cfg.device_ip or None
        self.foreign = 0
        self.frames_published = 0

    @property
    def last_data(self) -> float:
        """Receive time of the newest accepted data packet (-inf before the first)."""
        return self.decoder.last_packet

    def __call__(self, data: bytes, recv: float, source: str = "") -> None:
        ctx = self.ctx
        ctx.raw(data, recv, source)
        if source and self.device_ip is not None and source.rsplit(":", 1)[0] != self.device_ip:
            self.foreign += 1
            return
        self._publish(self.decoder.feed(data, recv))

    def _publish(self, out: List[Any]) -> None:
        ctx = self.ctx
        for m in out:
            if isinstance(m, ImuSample):
                if self.publish_imu:
                    ctx.publish(self.imu_topic, m)
            elif isinstance(m, PointCloud):
                self.frames_published += 1
                ctx.publish(self.cloud_topic, m)
            else:
                ctx.log.warning("%s", m.detail)
                ctx.health.count(f"notice_{m.kind}")

    def poll(self, now: float) -> None:
        self._publish(self.decoder.poll(now))

    def flush(self) -> None:
        self._publish(self.decoder.flush())


def feeder(ctx: DeviceContext) -> Pipeline:
    """The recording/replay contract: the callable every received data datagram goes through."""
    return Pipeline(ctx)
