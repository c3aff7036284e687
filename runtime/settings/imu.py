"""``[imu]``: bias and attitude estimation from the IMU stream (the ``imu`` task, algos/imu.py)."""

from __future__ import annotations

from typing import Annotated, List

from algos.imu import STANDARD_GRAVITY
from runtime.settings.base import Section, doc


class ImuSettings(Section, frozen=True, kw_only=True):
    """``[imu]``: bias and attitude estimation from the IMU stream.

    The task subscribes to ``imu`` (raw samples from the IMU devices), estimates gyro bias at
    standstill and roll/pitch from gravity, and publishes bias-corrected samples in base_link on
    ``imu.corrected``. Its rotation history answers "rotation between t0 and t1" for deskew and the
    scan matcher.
    """

    enabled: Annotated[bool, doc("run this task when an IMU device is configured")] = True
    device: Annotated[
        str, doc("IMU device whose estimate is the primary one (status, commands); empty = the first seen")
    ] = ""
    depth: Annotated[
        int, doc("mailbox depth on topic imu (policy latest); deep enough to ride out a long step", "messages", ge=1, le=4096)
    ] = 64
    history: Annotated[float, doc("length of the rotation history kept for deskew and priors", "s", gt=0, le=600)] = 20.0
    still_window: Annotated[float, doc("window over which stillness is judged", "s", gt=0, le=10)] = 0.5
    still_gyro_std: Annotated[
        float, doc("largest per-axis gyro standard deviation in the window that counts as rest", "rad/s", gt=0)
    ] = 0.01
    still_accel_std: Annotated[
        float, doc("largest per-axis accelerometer standard deviation in the window that counts as rest", "m/s²", gt=0)
    ] = 0.08
    still_gravity_tol: Annotated[
        float, doc("largest difference between the mean specific force and 1 g at rest", "m/s²", gt=0)
    ] = 0.5
    still_rate_max: Annotated[
        float, doc("largest |mean gyro - bias| at rest once a bias is known (rejects steady turns)", "rad/s", gt=0)
    ] = 0.02
    initial_rate_max: Annotated[
        float, doc("the same limit before the first bias estimate (an unknown bias can be a few °/s)", "rad/s", gt=0)
    ] = 0.1
    bias_tau: Annotated[float, doc("time constant of the gyro bias average at rest", "s", gt=0)] = 10.0
    zero_rate_when_still: Annotated[
        bool, doc("publish exactly zero angular rate while at rest (zero-velocity update)")
    ] = True
    kp: Annotated[float, doc("Mahony gain: how fast roll/pitch follow gravity", "1/s", ge=0, le=50)] = 1.0
    accel_gate: Annotated[
        float, doc("gravity corrects attitude only when | |a| - g | is below this", "m/s²", gt=0)
    ] = 1.0
    max_dt: Annotated[float, doc("longest gap between samples integrated as is (longer ones are clipped)", "s", gt=0)] = 0.1
    max_extrapolation: Annotated[float, doc("how far past the newest IMU sample a rotation query (deskew) extrapolates at its rate; later queries are held", "s", ge=0)] = 0.05
    gravity: Annotated[
        float, doc("local gravity: the specific force at rest (stillness test, attitude correction)", "m/s²", gt=0)
    ] = STANDARD_GRAVITY

    def check(self) -> List[str]:
        problems = []
        if self.initial_rate_max < self.still_rate_max:
            problems.append("initial_rate_max: must be >= still_rate_max")
        if self.max_dt > self.history:
            problems.append("max_dt: must be shorter than history")
        return problems
