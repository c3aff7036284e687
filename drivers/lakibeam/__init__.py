"""Transitional: the module moved into this package (split follows in the next commit)."""
from drivers.lakibeam.assembler import *  # noqa: F401,F403
