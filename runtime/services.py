"""Typed services that tasks offer to devices (and each other) through ``app.services``.

Why: a device that needs a task's state (the WT61C calibration commands ask the imu task whether the
device is still, and reset its bias and yaw afterwards) used to import the task module inside its
functions. A service typed by a :class:`typing.Protocol` is the meeting point instead: the task sets
it when it is built, the device reads it, and neither imports the other.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Protocol


class ImuEstimate(Protocol):
    """What the imu task offers about its per-device estimators (``runtime.tasks.imu.ImuState``)."""

    @property
    def primary(self) -> str:
        """The device whose estimate the rest of Scout uses by default."""
        ...

    def still(self, device: str = "") -> Optional[bool]:
        """True at rest, False moving, None when nothing recent is known."""
        ...

    def reset_bias(self, device: str = "") -> None:
        """Learn the gyro bias again (the device's own offsets changed)."""
        ...

    def zero_yaw(self, device: str = "") -> None:
        """The device's yaw was zeroed: zero the estimator's yaw too."""
        ...


@dataclass
class Services:
    """The service slots of one App; None until the providing task is built."""

    imu_estimate: Optional[ImuEstimate] = None
