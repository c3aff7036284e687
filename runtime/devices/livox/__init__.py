"""Livox Mid-360 devices: :mod:`.config`, :mod:`.ports` (shared sockets), :mod:`.pipeline` (the feed
path), :mod:`.device` (``livox``: control + data), :mod:`.twin` (``livox-emulator``), :mod:`.decode`."""
