"""Transitional: the module moved into this package (split follows in the next commit)."""
from drivers.livox.decoder import *  # noqa: F401,F403
