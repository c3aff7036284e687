"""Algorithm parameters with the product's defaults, for tests.

Why: the parameter classes in algos/ have no defaults; the product builds them from the settings
structs (runtime/settings/) through :func:`runtime.settings.convert.to_params`. These helpers build
them the same way from the default settings, so an algorithm test runs on what ``scout`` runs, and a
test that needs another value names it: ``icp(max_iterations=50)``, ``odometry(icp=icp(...))``.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from algos.cloud_to_scan import CloudToScanParams
from algos.decision import DriveDecision, Ramp
from algos.icp import IcpParams, Matcher
from algos.grid import GridParams
from algos.imu import ImuFilterParams, RotationHistory
from algos.obstacles import Footprint, ObstacleParams
from algos.correlative import CorrelativeParams
from algos.odometry_params import OdometryParams
from algos.posegraph import PoseGraphParams
from runtime.pipeline2d import icp_params, odometry_params
from runtime.settings.slam import SlamSettings
from runtime.tasks.mapping.slam import loop_params
from runtime.settings.decision import DecisionSettings
from runtime.settings.imu import ImuSettings
from runtime.settings.mapping import MappingSettings
from runtime.settings.obstacles import ObstacleSettings
from runtime.settings.odometry import OdometrySettings
from runtime.tasks.decision import drive_decision
from runtime.tasks.imu import params_from_settings
from runtime.tasks.mapping.builder import grid_params
from runtime.tasks.obstacles import cloud_params, params_from


def icp(**overrides: Any) -> IcpParams:
    """``[odometry.icp]`` defaults, with ``overrides``."""
    return replace(icp_params(OdometrySettings()), **overrides)


def table(**overrides: Any) -> dict:
    """The ``[odometry]`` point-table knobs (``build_table`` / ``Reference.from_scan`` keywords), with
    ``overrides``."""
    o = OdometrySettings()
    out = dict(
        max_segment_length=o.max_segment_length,
        normal_window=o.normal_window,
        max_flatness=o.max_flatness,
        segment_range_factor=o.segment_range_factor,
    )
    unknown = set(overrides) - set(out)
    if unknown:
        raise TypeError(f"not a table knob: {sorted(unknown)}")
    out.update(overrides)
    return out


def grid(**overrides: Any) -> GridParams:
    """``[mapping]`` grid defaults, with ``overrides`` (GridParams' own names: ``max_cells``)."""
    return replace(grid_params(MappingSettings()), **overrides)


def matcher(**overrides: Any) -> Matcher:
    """A matcher on the ``[odometry.icp]`` defaults, with ``overrides``."""
    return Matcher(icp(**overrides))


def posegraph(**overrides: Any) -> PoseGraphParams:
    """``[slam] graph_*`` defaults, with ``overrides``."""
    return replace(loop_params(SlamSettings(), OdometrySettings()).graph, **overrides)


def correlative(**overrides: Any) -> CorrelativeParams:
    """``[slam] search_*`` defaults, with ``overrides``."""
    return replace(loop_params(SlamSettings(), OdometrySettings()).search, **overrides)


def odometry(**overrides: Any) -> OdometryParams:
    """``[odometry]`` defaults, with ``overrides`` (``icp=icp(...)`` for the matcher's)."""
    return replace(odometry_params(OdometrySettings()), **overrides)


def obstacles(**overrides: Any) -> ObstacleParams:
    """``[obstacles]`` defaults, with ``overrides`` (``footprint=footprint(...)``)."""
    return replace(params_from(ObstacleSettings()), **overrides)


def footprint(**overrides: Any) -> Footprint:
    """The ``[obstacles]`` default footprint, with ``overrides``."""
    return replace(params_from(ObstacleSettings()).footprint, **overrides)


def cloud(**overrides: Any) -> CloudToScanParams:
    """``[obstacles]`` ``cloud_*`` defaults, with ``overrides``."""
    return replace(cloud_params(ObstacleSettings()), **overrides)


def imu(**overrides: Any) -> ImuFilterParams:
    """``[imu]`` defaults, with ``overrides``."""
    return replace(params_from_settings(ImuSettings()), **overrides)


def rotation_history(capacity: int = 2048, **overrides: Any) -> RotationHistory:
    """A rotation history with the ``[imu]`` defaults (``max_extrapolation``, ``max_dt``), with
    ``overrides``; ``capacity`` is the test's buffer size."""
    s = ImuSettings()
    kw = dict(max_extrapolation=s.max_extrapolation, max_dt=s.max_dt)
    kw.update(overrides)
    return RotationHistory(capacity=capacity, **kw)


def decision(**overrides: Any) -> DriveDecision:
    """A decision core on the ``[decision]`` defaults, with ``overrides`` (``ramp=ramp(...)``)."""
    return replace(drive_decision(DecisionSettings()), **overrides)


def ramp(**overrides: Any) -> Ramp:
    """The ``[decision]`` default ramp, with ``overrides``."""
    return replace(drive_decision(DecisionSettings()).ramp, **overrides)
