"""IMU devices: ``wt61c`` (serial), ``wit-i2c`` (JY901-style registers over smbus2) and their twins.

Modules by role: :mod:`.config` (the config structs), :mod:`.publisher` (frame handling shared by
both transports), :mod:`.serial` (``wt61c``), :mod:`.i2c` (``wit-i2c``), :mod:`.commands` (the
``imu.*`` control commands), :mod:`.device` (the device types and the replay feeder), :mod:`.twin`
(``wt61c-emulator`` and ``wit-i2c-emulator``) and :mod:`.decode` (``scout decode wt61c``).
"""
