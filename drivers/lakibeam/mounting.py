"""Where a Lakibeam1 sits in base_link (:class:`Mounting`) and how its azimuth reads as an angle
(:class:`AzimuthConvention`); :class:`~drivers.lakibeam.assembler.ScanAssembler` folds both into one
permutation of its angular grid."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Mounting:
    """Where the sensor sits in base_link: position (m), yaw (rad), and whether it is upside down.

    ``upside_down`` means rolled by 180° about the sensor's own x axis (its y and z flip), applied
    before ``yaw``. A sensor flipped about its y axis instead is the same plus ``yaw`` += π.
    """

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    upside_down: bool = False


@dataclass(frozen=True)
class AzimuthConvention:
    """How device azimuth θ maps to an angle in the sensor's own frame: ``zero + sense·θ`` (rad).

    Default: Richbeam's scan node (θ − 180°, counter-clockwise); see the module docstring.
    """

    zero: float = -math.pi
    sense: int = 1  # +1: azimuth grows counter-clockwise seen from above; -1: clockwise
