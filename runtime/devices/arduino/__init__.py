"""The Arduino motor link: :mod:`.config`, :mod:`.link` (MotorLink: transport, policy, alive gate),\n:mod:`.device` (``arduino``), :mod:`.twin` (``arduino-emulator``), :mod:`.decode`."""
