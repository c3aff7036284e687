"""Lakibeam1 2D LiDAR devices: :mod:`.config`, :mod:`.device` (``lakibeam``: feed path, live driver),
:mod:`.twin` (``lakibeam-emulator``) and :mod:`.decode` (``scout decode lakibeam``)."""
