"""A Livox Mid-360 twin: ray-cast point packets and IMU packets over loopback UDP, control answered.

What it reproduces (wire facts: ../shared/protocols.md §2):

* **Point packets** of data type 1, 2 or 3, 96 points each, 480 µs apart (200 000 points/s, 2083.3
  packets/s), ``time_interval`` 4750 (475 µs: the first-to-last span at 5 µs per point), crc32 left 0 as
  the firmware does for point packets, udp_cnt +1 per packet, u64 ns timestamps of the sensor clock
  (time since power-on with time_type 0, or an epoch-based clock after a simulated PTP lock).
* **IMU packets** at 200 Hz (dot_num 1, 60 bytes, crc32 filled), gyro in rad/s and acceleration in g,
  from the pose source's motion (specific force, so +1 g on the up axis at rest).
* **Control**: discovery ACKs (to the sender, where the real sensor broadcasts), 0x0100 parameter writes
  (data type, pattern, host IP/ports for points, IMU and state, work mode normal/standby, IMU enable,
  point send enable) validated with the real return codes and applied atomically, 0x0101 inquire,
  0x0200 reboot (silence, then the counters and the power-on clock restart).
* **Faults** for tests: packet loss, reordering (a packet held back behind the next one), duplication,
  bad CRCs (a wrong non-zero crc32 in point packets, a flipped bit under the crc in IMU packets), packets
  from a foreign source address, and dropped control requests (to exercise ACK timeout and retry).

The scene is the simulator's 2D world extruded to 3D: every segment is a wall from the floor (z = 0) up
to its height (capped by the ceiling), plus the floor and a ceiling (``ceiling`` m; by default the
tallest wall). The sensor's field of view is 360° in azimuth and −7°..+52° in elevation; the pattern
sweeps four lines, each zig-zagging through a quarter of the elevation range at an azimuth-incommensurate
rate while the head turns at 10 Hz, so successive revolutions land between earlier points, as the
Mid-360's non-repetitive pattern does (``repetitive`` makes it repeat each revolution).

Ray casting (:class:`Caster3D`). The world has few distinct wall heights (8 in the default plan), and
for walls of one height the nearest one in an azimuth decides: a ray that passes over it (upwards)
passes over every farther one, and a ray that reaches the floor first (downwards) never gets to the
farther ones. So per height group and azimuth bin the nearest segment is tabulated from the current
origin (recomputed only after the origin moved ``relut_distance``), and each ray is then intersected
exactly with its bin's segment from its own origin (and, where the table changes segment, with the
neighbouring bins' segments): the cost per point is a handful of operations per height group instead
of one per segment, which is what makes 200 000 points/s affordable in Python. A ray can still miss a
segment narrower than one bin (0.125°) seen past a nearer one's end, and the segment choice is made
from an origin up to ``relut_distance`` away; both are rare and only ever lose or shift a return.

Pose source: any object with ``pose_at(t) -> (x, y, yaw)`` (t in seconds of simulated time); if it also
has ``poses_at(t_array)`` that is used per point, and ``motion_at(t)`` (specific force and angular rate
in the body frame, roll/pitch/yaw, as :class:`runtime.sim.scenario.Scenario` provides) feeds the IMU
and the attitude; without it the IMU is differentiated from ``pose_at`` and the body is kept level.

Modules: :mod:`.geometry` (constants, ray caster, scan pattern), :mod:`.state` (options, faults,
device state), :mod:`.packets` (packet generation), :mod:`.emulator` (the asyncio twin). Run it alone
(another process, e.g. to measure the driver's CPU share)::

    python -m runtime.emulators.livox --device-ip 127.0.0.2 --host-ip 127.0.0.1 --duration 60
"""
