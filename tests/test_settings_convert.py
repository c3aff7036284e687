"""Settings structs and algos parameter classes declare the same knobs (runtime/settings/convert.py).

For each (settings struct, parameter class) pair: every parameter field without a default is a
settings field (same name, after the pair's prefix or rename) or is listed as built by the caller;
every parameter field with a default is listed as run-time state; and every settings field the
parameter class does not take is listed with the reason it exists. A knob added on one side only
fails here, so the algorithms never run on a value the config cannot set.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, Mapping, Set, Type, get_type_hints

import msgspec
import pytest

from algos.cloud_to_scan import CloudToScanParams
from algos.decision import DriveDecision, Ramp
from algos.icp import IcpParams
from algos.grid import GridParams
from algos.imu import ImuFilterParams
from algos.obstacles import Hysteresis, ObstacleParams
from algos.loops import LoopParams
from algos.odometry_params import OdometryParams
from algos.odometry3d import Odometry3DParams
from runtime.pipeline2d import icp_params, odometry_params
from runtime.pipeline3d import odometry_params as lio_odometry_params
from runtime.settings.convert import to_params
from runtime.settings.decision import DecisionSettings
from runtime.settings.imu import ImuSettings
from runtime.settings.mapping import MappingSettings
from runtime.settings.lio import LioSettings
from runtime.settings.obstacles import ObstacleSettings
from runtime.settings.odometry import IcpSettings, OdometrySettings
from runtime.settings.slam import SlamSettings
from runtime.tasks.decision import drive_decision
from runtime.tasks.imu import params_from_settings
from runtime.tasks.mapping.builder import grid_params
from runtime.tasks.obstacles import cloud_params, params_from
from runtime.tasks.mapping.slam import loop_params

_OBSTACLE_TASK = {
    "enabled": "builds the task",
    "sensor_x": "the task moves scans not in base_link into it",
    "sensor_y": "(same)",
    "sensor_yaw": "(same)",
    "clear_scans": "Hysteresis (its own pair)",
    "source_timeout": "the task's fusion of sources",
    "sources": "the task's choice of sources",
    "max_clusters": "size of the ObstacleState message",
}


@dataclass
class Pair:
    settings: Type[msgspec.Struct]
    params: type
    #: the product's conversion, from default settings
    product: Callable[[Any], Any]
    prefix: str = ""
    names: Mapping[str, str] = field(default_factory=dict)
    #: parameter fields the caller derives (not one settings field), with how
    caller: Mapping[str, str] = field(default_factory=dict)
    #: parameter fields with a default: run-time state, not knobs
    state: Mapping[str, str] = field(default_factory=dict)
    #: settings fields (within the prefix) that the parameter class does not take, with why
    settings_only: Mapping[str, str] = field(default_factory=dict)


PAIRS = [
    Pair(
        MappingSettings,
        GridParams,
        grid_params,
        names={"max_cells": "max_map_cells"},
        settings_only={
            "enabled": "builds the task",
            "maps_dir": "the session's folders",
            "gate_rotation_rate": "the mapper's RotationGate",
            "scan_topic": "task wiring",
            "imu_topic": "task wiring",
            "min_travel": "the mapper's throttle",
            "min_turn": "(same)",
            "autostart": "the session state machine",
            "on_start": "(same)",
            "autosave_interval": "(same)",
            "occupied_thresh": "the map file writer (Nav2 thresholds)",
            "free_thresh": "(same)",
            "save_png": "the map file writer",
            "png_compression": "(same)",
            "queue_depth": "the task's mailbox",
            "mcap": "the session writer (session.mcap)",
            "mcap_max_bytes": "(same)",
        },
    ),
    Pair(IcpSettings, IcpParams, lambda s: icp_params(OdometrySettings(icp=s))),
    Pair(
        OdometrySettings,
        OdometryParams,
        odometry_params,
        settings_only={
            "enabled": "builds the task",
            "scan_topic": "task wiring",
            "scan_device": "task wiring",
            "imu_topic": "task wiring",
            "publish_topic": "task wiring",
            "executor": "live task: worker thread",
            "max_scan_gap": "the pipeline resets its velocity model (runtime/pipeline2d.py)",
            "prior": "the pipeline chooses the first guess",
            "min_range": "the pipeline turns ranges into points (scan_to_points)",
            "max_range": "(same)",
            "carmen": "reading CARMEN logs (scout replay)",
        },
    ),
    Pair(ObstacleSettings, ObstacleParams, params_from, settings_only=dict(
        _OBSTACLE_TASK, **{k: "CloudToScanParams (its own pair)" for k in ObstacleSettings.__struct_fields__ if k.startswith("cloud_")}
    )),
    Pair(
        ObstacleSettings,
        CloudToScanParams,
        cloud_params,
        prefix="cloud_",
        caller={"origin": "(cloud_origin_x, cloud_origin_y)"},
        settings_only={
            "cloud_to_scan": "builds the cloud-to-scan task",
            "cloud_origin_x": "origin",
            "cloud_origin_y": "origin",
        },
    ),
    Pair(
        ObstacleSettings,
        Hysteresis,
        lambda s: to_params(s, Hysteresis),
        state={"level": "current level", "_calm": "scans calm so far", "_worst_calm": "worst of those"},
        settings_only={k: "ObstacleParams / CloudToScanParams / the task" for k in ObstacleSettings.__struct_fields__
                       if k != "clear_scans"},
    ),
    Pair(
        ImuSettings,
        ImuFilterParams,
        params_from_settings,
        settings_only={
            "enabled": "builds the task",
            "device": "which device is the primary one",
            "depth": "the task's mailbox",
            "history": "the task's RotationHistory length",
            "max_extrapolation": "the task's RotationHistory extrapolation bound",
        },
    ),
    Pair(
        DecisionSettings,
        Ramp,
        lambda s: drive_decision(s).ramp,
        names={"accel": "accel_limit", "decel": "decel_limit"},
        state={"value": "current duty"},
        settings_only={k: "DriveDecision / the task" for k in DecisionSettings.__struct_fields__
                       if k not in ("accel_limit", "decel_limit")},
    ),
    Pair(
        DecisionSettings,
        DriveDecision,
        drive_decision,
        names={"max_manual_speed": "manual_max_speed"},
        caller={"policy": "Policy.from_strings(critical ... clear)", "ramp": "Ramp (its own pair)"},
        state={"mode": "current mode (set from start_mode at start)", "manual_speed": "current manual duty"},
        settings_only={
            "enabled": "builds the task",
            "critical": "policy",
            "moderate": "policy",
            "friendly": "policy",
            "clear": "policy",
            "accel_limit": "ramp",
            "decel_limit": "ramp",
            "stale_after": "the task's failsafe",
            "stall_limit": "the task's failsafe",
            "tick": "the task's timer",
            "start_mode": "mode at start",
        },
    ),
    Pair(
        SlamSettings,
        LoopParams,
        lambda s: loop_params(s, OdometrySettings()),
        caller={k: "[odometry]'s keyframe-table settings" for k in
                ("max_segment_length", "normal_window", "max_flatness", "segment_range_factor")},
        settings_only={"enabled": "builds the back end", "queue_depth": "the live worker's queue (runtime.tasks.mapping.live_slam)",
                       "feed_odometry": "the session hands map->odom to the odometry task (runtime.tasks.mapping.session)",
                       **{k: "node memory and the live grid: the back end around the closer (runtime.tasks.mapping.slam)" for k in
                          ("node_cover_xy", "node_cover_yaw", "max_node_scans", "rebuild_min_shift", "rebuild_min_interval",
                           "node_min_range")}},
    ),
    Pair(
        LioSettings,
        Odometry3DParams,
        lio_odometry_params,
        settings_only={**{k: "runtime.pipeline3d outputs (cloud.pcd, the height-band grid)" for k in (
            "cloud_voxel", "cloud_max_points", "grid_z_min", "grid_z_max")},
            **{k: "the live task (runtime/tasks/lio.py)" for k in (
                "enabled", "use_imu", "deskew", "still_samples", "max_imu_wait", "worker", "worker_nice",
                "min_frame_share", "min_frame_coverage", "heap_trim_interval",
                "heap_mmap_threshold")},
            **{k: "runtime.pipeline3d: a lost stream's recovery" for k in (
                "recover_after", "recover_radius", "recover_speed", "recover_step", "reinit_after")}},
    ),
]


def _has_default(f: dataclasses.Field) -> bool:
    return f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING


def _prefixed(tp: type, prefix: str) -> Set[str]:
    """Settings fields a nested parameter dataclass takes by prefix (a dataclass in it: its prefix too)."""
    hints = get_type_hints(tp)
    out: Set[str] = set()
    for g in dataclasses.fields(tp):
        h = hints[g.name]
        if isinstance(h, type) and dataclasses.is_dataclass(h):
            out |= _prefixed(h, prefix + g.name + "_")
        else:
            out.add(prefix + g.name)
    return out


def _taken(pair: Pair) -> Set[str]:
    """Settings fields the parameter class takes (nested dataclasses: the sub-struct or prefix)."""
    hints = get_type_hints(pair.params)
    sfields = pair.settings.__struct_fields__
    out: Set[str] = set()
    for f in dataclasses.fields(pair.params):
        if f.name in pair.caller or _has_default(f):
            continue
        key = pair.names.get(f.name, pair.prefix + f.name)
        tp = hints[f.name]
        if isinstance(tp, type) and dataclasses.is_dataclass(tp) and key not in sfields:
            sub = _prefixed(tp, key + "_")
            assert sub <= set(sfields), f"{pair.params.__name__}.{f.name}: no settings {sorted(sub - set(sfields))}"
            out |= sub
        else:
            assert key in sfields, f"{pair.params.__name__}.{f.name}: no settings field {key!r} in {pair.settings.__name__}"
            out.add(key)
    return out


@pytest.mark.parametrize("pair", PAIRS, ids=lambda p: f"{p.settings.__name__}-{p.params.__name__}")
def test_field_sets_agree(pair: Pair) -> None:
    fields = {f.name: f for f in dataclasses.fields(pair.params)}
    assert set(pair.caller) <= set(fields)
    with_default = {n for n, f in fields.items() if _has_default(f)}
    assert with_default == set(pair.state), "a parameter field with a default that is not state: a default outside settings"
    taken = _taken(pair)
    in_scope = {k for k in pair.settings.__struct_fields__ if k.startswith(pair.prefix)}
    assert in_scope - taken == set(pair.settings_only), "settings fields not taken must be listed with a reason"
    assert not (taken & set(pair.settings_only))


@pytest.mark.parametrize("pair", PAIRS, ids=lambda p: f"{p.settings.__name__}-{p.params.__name__}")
def test_product_conversion_takes_the_settings_values(pair: Pair) -> None:
    """The product's conversion of default settings carries each settings value unchanged."""
    s = pair.settings()
    p = pair.product(s)
    assert isinstance(p, pair.params)
    hints = get_type_hints(pair.params)
    for f in dataclasses.fields(pair.params):
        if f.name in pair.caller or _has_default(f):
            continue
        key = pair.names.get(f.name, pair.prefix + f.name)
        tp = hints[f.name]
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            continue  # checked by the nested pair, or below for prefixed sub-structs
        assert getattr(p, f.name) == getattr(s, key), f.name


def test_nested_struct_from_prefixed_fields() -> None:
    s = ObstacleSettings(footprint_length=1.2, footprint_width=0.5, footprint_center_x=0.3)
    fp = params_from(s).footprint
    assert (fp.length, fp.width, fp.center_x) == (1.2, 0.5, 0.3)


def test_nested_struct_from_sub_struct() -> None:
    p = odometry_params(OdometrySettings(icp=IcpSettings(max_iterations=7), keyframe_scans=3))
    assert p.icp.max_iterations == 7 and p.keyframe_scans == 3


def test_overrides_and_errors() -> None:
    assert to_params(IcpSettings(), IcpParams, max_iterations=3).max_iterations == 3
    with pytest.raises(TypeError):
        to_params(IcpSettings(), IcpParams, no_such_knob=1)
    with pytest.raises(KeyError):
        to_params(ImuSettings(), IcpParams)


def test_every_knob_read_by_odometry_is_configurable() -> None:
    """The twist caps (issue 10) were algos-only defaults before; now the config sets them."""
    d: Dict[str, float] = {"min_twist_dt": 0.02, "max_speed": 3.0, "max_turn_rate": 4.0}
    p = odometry_params(OdometrySettings(**d))
    assert (p.min_twist_dt, p.max_speed, p.max_turn_rate) == (0.02, 3.0, 4.0)
