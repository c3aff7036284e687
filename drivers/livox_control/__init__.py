"""Transitional: the module moved into this package (split follows in the next commit)."""
from drivers.livox_control.frames import *  # noqa: F401,F403
