"""File formats: bytes <-> messages and arrays, no process wiring (no settings, no App, no clock).

pcap/pcapng captures (:mod:`.pcap`), CARMEN logs (:mod:`.carmen`, :mod:`.carmen_replay`), Scout's
recording container (:mod:`.recording`) and the files of a mapping session: atomic writes and the
two-phase commit (:mod:`.atomic`), session folders (:mod:`.sessiondir`), the Nav2 map pair
(:mod:`.nav2map`), PNG (:mod:`.png`), the preview (:mod:`.preview`, font in :mod:`.glyphs`) and TUM
trajectories (:mod:`.tum`). Like every driver module, these import only ``runtime.messages`` and
``runtime.wire`` from the runtime (besides stdlib, numpy and msgspec).
"""
