"""The whole config: :class:`ScoutConfig`, one field per top-level table (BRIEF §2 outline)."""

from __future__ import annotations

from typing import Annotated, Dict, List

import msgspec

from runtime.settings.base import DeviceConfig, doc
from runtime.settings.core import BusSettings, ControlSettings, HealthSettings, LoggingSettings, RuntimeSettings
from runtime.settings.decision import DecisionSettings
from runtime.settings.deskew import DeskewSettings
from runtime.settings.imu import ImuSettings
from runtime.settings.lio import LioSettings
from runtime.settings.mapping import MappingSettings
from runtime.settings.motor import MotorSettings
from runtime.settings.obstacles import ObstacleSettings
from runtime.settings.odometry import OdometrySettings
from runtime.settings.recording import RecordingSettings
from runtime.settings.rosbag import RosbagSettings
from runtime.settings.sim import SimSettings
from runtime.settings.slam import SlamSettings
from runtime.settings.viz import VizSettings


#: Device types that drive the motors (the Arduino and its twin).
MOTOR_TYPES = ("arduino", "arduino-emulator")


class ScoutConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """A complete Scout configuration. Every table is optional; every key has a default."""

    control: ControlSettings = ControlSettings()
    logging: LoggingSettings = LoggingSettings()
    runtime: RuntimeSettings = RuntimeSettings()
    health: HealthSettings = HealthSettings()
    bus: BusSettings = BusSettings()
    devices: Dict[str, DeviceConfig] = {}
    imu: ImuSettings = ImuSettings()
    deskew: DeskewSettings = DeskewSettings()
    odometry: OdometrySettings = OdometrySettings()
    lio: LioSettings = LioSettings()
    mapping: MappingSettings = MappingSettings()
    slam: SlamSettings = SlamSettings()
    obstacles: ObstacleSettings = ObstacleSettings()
    decision: DecisionSettings = DecisionSettings()
    motor: MotorSettings = MotorSettings()
    recording: RecordingSettings = RecordingSettings()
    sim: SimSettings = SimSettings()
    rosbag: RosbagSettings = RosbagSettings()
    viz: VizSettings = VizSettings()
    profile: Annotated[str, doc("free-form profile name shown in status (handheld, rover, sim)")] = "custom"
    #: Where this config was loaded from (set by the loader, not a key).
    source: str = ""

    def enabled_devices(self) -> Dict[str, DeviceConfig]:
        return {n: d for n, d in self.devices.items() if d.enabled}

    def motor_devices(self) -> List[str]:
        """The enabled motor controllers: with one, the rover's safety chain (obstacles, decision)
        runs, and a mapping session also keeps the obstacle states and drive commands."""
        return [n for n, d in self.enabled_devices().items() if d.type_name in MOTOR_TYPES]
