"""The ``imu`` task: raw IMU samples in, bias-corrected base_link samples out, stillness and rotation
history for the rest of Scout.

* Subscribes ``imu`` (policy ``latest``, depth ``[imu] depth``: deep enough that a long algorithm step
  does not lose samples, bounded so latency can never grow), one estimator per device.
* Rotates samples from ``imu_link`` into ``base_link`` with the device's configured mounting
  (``mounting_rpy``) unless the device already published in base_link.
* Publishes on ``imu.corrected``: accel in base_link, gyro bias-corrected (exactly zero while still,
  when ``zero_rate_when_still``), ``device_rpy`` passed through unchanged for reference.
* Exposes :class:`ImuState` through :func:`get` (``runtime.tasks.imu.get(app)``): ``still()``,
  ``history()`` (an :class:`algos.imu.RotationHistory` in base_link: ``rotation_between(t0, t1)``,
  ``yaw_between``, ``yaw_at(times)``), ``attitude()``, plus the ``imu`` status section and the
  ``imu.status`` control command. IMU device commands (calibrate, zero-yaw, ...) ask it whether the
  device is moving.
* Is ``app.imu_relay`` (:class:`runtime.services.ImuRelay`): ``settled()`` says whether everything
  the devices published on ``imu`` has been republished, which the odometry task waits for instead
  of looking into this task's mailbox.

Times (sample ages, "is the newest sample stale?") come from ``app.clock``, so a replay sees the
recorded receive times as the live service saw the host clock.
"""

from __future__ import annotations

import math
import time
import weakref
from typing import TYPE_CHECKING, Any, Dict, List, Optional, Sequence, Tuple

from algos.imu import ImuEstimator, ImuFilterParams, RotationHistory, rpy_from_quat, rpy_matrix
from runtime.bus import Subscription
from runtime.messages import ImuSample
from runtime.settings.convert import to_params
from runtime.stats import RateMeter, Window
from runtime.supervisor import ORDER_ALGO, TaskSpec, TaskState

if TYPE_CHECKING:  # pragma: no cover
    from runtime.app import App
    from runtime.settings.imu import ImuSettings

TOPIC_IN = "imu"
TOPIC_OUT = "imu.corrected"
#: Device types whose samples this task processes (their configs carry ``mounting_rpy``).
IMU_DEVICE_TYPES = ("wt61c", "wit-i2c", "wt61c-emulator", "wit-i2c-emulator")

_STATES: "weakref.WeakKeyDictionary[Any, ImuState]" = weakref.WeakKeyDictionary()


def get(app: "App") -> Optional["ImuState"]:
    """The running imu task's state for this App (None when the task is not built)."""
    return _STATES.get(app)


def rotation_history(app: "App", device: str = "") -> Optional[RotationHistory]:
    """Shortcut for the odometry/deskew tasks: the primary (or named) device's rotation history."""
    st = get(app)
    return st.history(device) if st is not None else None


def params_from_settings(s: "ImuSettings") -> ImuFilterParams:
    """The estimator parameters of an ``[imu]`` section."""
    return to_params(s, ImuFilterParams)


class DeviceTrack:
    """Estimation state of one IMU device."""

    def __init__(
        self, name: str, params: ImuFilterParams, history_s: float, max_extrapolation: float,
        mounting: Optional[Sequence[float]],
    ) -> None:
        self.name = name
        self.est = ImuEstimator(params)
        # Capacity for the history length at up to 200 Hz.
        self.hist = RotationHistory(
            capacity=max(64, int(history_s * 200)), max_extrapolation=max_extrapolation, max_dt=params.max_dt
        )
        self.r: Optional[Tuple[Tuple[float, ...], ...]] = None
        if mounting is not None and any(abs(v) > 0 for v in mounting):
            m = rpy_matrix(*mounting)
            self.r = tuple(tuple(float(x) for x in row) for row in m)
        self.age = Window(1024)
        self.rate = RateMeter(2.0)
        self.samples = 0
        self.last: Optional[ImuSample] = None

    def rotate(self, v: Sequence[float]) -> Tuple[float, float, float]:
        r = self.r
        if r is None:
            return (float(v[0]), float(v[1]), float(v[2]))
        return (
            r[0][0] * v[0] + r[0][1] * v[1] + r[0][2] * v[2],
            r[1][0] * v[0] + r[1][1] * v[1] + r[1][2] * v[2],
            r[2][0] * v[0] + r[2][1] * v[1] + r[2][2] * v[2],
        )

    def process(self, msg: ImuSample, now: float) -> ImuSample:
        if msg.frame_id == "base_link":
            a = msg.accel
            g = msg.gyro
        else:
            a = self.rotate(msg.accel)
            g = self.rotate(msg.gyro)
        e = self.est.update(msg.stamp, a, g)
        self.hist.add(msg.stamp, e.gyro, e.up)
        self.samples += 1
        self.age.add(now - msg.stamp)
        self.rate.tick(now)
        out = ImuSample(
            stamp=msg.stamp,
            recv=msg.recv,
            device=msg.device,
            frame_id="base_link",
            accel=a,
            gyro=e.gyro,
            device_rpy=msg.device_rpy,
            temperature=msg.temperature,
        )
        self.last = out
        return out

    def status(self, now: float) -> Dict[str, Any]:
        est = self.est
        r, p, y = rpy_from_quat(est.q)
        span = self.hist.span()
        return {
            "samples": self.samples,
            "rate_hz": round(self.rate.rate(now), 2),
            "sample_age_ms": self.age.summary(1e3),
            "still": est.still,
            "still_for_s": (
                round(est.t_last - est.still_since, 3)
                if est.still and est.still_since is not None and est.t_last is not None
                else 0.0
            ),
            "bias_valid": est.bias_valid,
            "gyro_bias_rad_s": [round(b, 6) for b in est.bias],
            "gyro_bias_deg_s": [round(math.degrees(b), 4) for b in est.bias],
            "rpy_rad": [round(r, 5), round(p, 5), round(y, 5)],
            "gyro_std": round(self.est.detector.gyro_std, 6) if math.isfinite(self.est.detector.gyro_std) else None,
            "accel_std": round(self.est.detector.accel_std, 6) if math.isfinite(self.est.detector.accel_std) else None,
            "history_s": round(span[1] - span[0], 3) if len(self.hist) else 0.0,
            "gaps": est.gaps,
            "time_backwards": est.backwards,
        }


class ImuState:
    """What the imu task shares with the rest of the process (see the module docstring)."""

    def __init__(self, app: "App") -> None:
        self.app = app
        s = app.cfg.imu
        self.settings = s
        self.params = params_from_settings(s)
        self.tracks: Dict[str, DeviceTrack] = {}
        self.primary = s.device
        #: The task's input mailbox while it runs (for :meth:`settled`).
        self.inbox: Optional[Subscription] = None

    def settled(self) -> bool:
        """True when no sample waits in the task's input: all were republished, in order."""
        return self.inbox is None or not len(self.inbox)

    def track(self, device: str) -> DeviceTrack:
        tr = self.tracks.get(device)
        if tr is None:
            dcfg = self.app.cfg.devices.get(device)
            mounting = getattr(dcfg, "mounting_rpy", None) if dcfg is not None else None
            tr = self.tracks[device] = DeviceTrack(
                device, self.params, self.settings.history, self.settings.max_extrapolation, mounting
            )
            if not self.primary:
                self.primary = device
        return tr

    def _pick(self, device: str = "") -> Optional[DeviceTrack]:
        name = device or self.primary
        return self.tracks.get(name) if name else None

    # -- queries for other tasks and commands --
    def still(self, device: str = "") -> Optional[bool]:
        """True at rest, False moving, None when nothing is known yet (no samples, or stale)."""
        tr = self._pick(device)
        if tr is None or tr.last is None:
            return None
        if self.app.clock() - tr.last.recv > max(0.5, 2 * self.settings.still_window):
            return None
        return tr.est.still

    def history(self, device: str = "") -> Optional[RotationHistory]:
        tr = self._pick(device)
        return tr.hist if tr is not None else None

    def attitude(self, device: str = "") -> Optional[Tuple[float, float, float]]:
        """(roll, pitch, yaw) of base_link from the estimator (yaw integrated, arbitrary origin)."""
        tr = self._pick(device)
        return rpy_from_quat(tr.est.q) if tr is not None and tr.est.initialised else None

    def bias(self, device: str = "") -> Optional[Tuple[float, float, float]]:
        tr = self._pick(device)
        return tr.est.bias if tr is not None else None

    def zero_yaw(self, device: str = "") -> None:
        tr = self._pick(device)
        if tr is not None:
            tr.est.zero_yaw()

    def reset_bias(self, device: str = "") -> None:
        tr = self._pick(device)
        if tr is not None:
            tr.est.reset_bias()

    def status(self) -> Dict[str, Any]:
        now = self.app.clock()
        return {
            "primary": self.primary,
            "devices": {n: tr.status(now) for n, tr in self.tracks.items()},
        }

    def summary(self) -> str:
        tr = self._pick()
        if tr is None:
            return ""
        state = "still" if tr.est.still else "moving"
        p99 = tr.age.percentile(99)
        return f"imu {state} age p99 {p99 * 1e3:.1f} ms" if p99 == p99 else f"imu {state}"


def build(app: "App") -> List[TaskSpec]:
    s = app.cfg.imu
    if not s.enabled:
        return []
    if not any(d.type_name in IMU_DEVICE_TYPES for d in app.cfg.enabled_devices().values()):
        return []
    state = ImuState(app)
    _STATES[app] = state
    app.imu_relay = state
    app.imu_estimate = state  # what the IMU devices' calibration commands ask
    app.status_providers["imu"] = state.status
    app.summary_providers["imu"] = state.summary
    if "imu.status" not in app.control.handlers:

        async def _status(args: Dict[str, Any]) -> Dict[str, Any]:
            return state.status()

        app.control.register("imu.status", _status)

    async def run(ts: TaskState) -> None:
        sub = app.bus.subscribe(TOPIC_IN, "imu-task", depth=s.depth, policy="latest")
        state.inbox = sub
        out = app.bus.topic(TOPIC_OUT)
        try:
            while True:
                first = await sub.get()
                t0 = time.perf_counter()
                batch = [first]
                batch += sub.drain()
                now = app.clock()
                for msg in batch:
                    if not isinstance(msg, ImuSample):
                        continue
                    out.publish(state.track(msg.device).process(msg, now))
                ts.step(time.perf_counter() - t0)
        finally:
            state.inbox = None
            sub.close()

    return [TaskSpec("imu", run, order=ORDER_ALGO)]
