"""Sections of the runtime itself: control socket, logging, loop, supervision, health, bus depths."""

from __future__ import annotations

from typing import Annotated, List, Literal

from runtime.settings.base import Section, doc


class ControlSettings(Section, frozen=True, kw_only=True):
    """``[control]``: the UNIX control socket (newline-delimited JSON). No TCP listener exists."""

    socket: Annotated[str, doc("path of the control socket (created with mode 0660)", min_length=1)] = (
        "/run/scout/control.sock"
    )
    max_request_bytes: Annotated[int, doc("longest request line accepted", "bytes", ge=64, le=1048576)] = 65536
    max_clients: Annotated[int, doc("concurrent control connections", ge=1, le=256)] = 16
    idle_timeout: Annotated[
        float, doc("a connection with no complete request (or an unread reply) for this long is closed", "s",
                   gt=0, le=3600)
    ] = 5.0


class LoggingSettings(Section, frozen=True, kw_only=True):
    """``[logging]``: readable lines on stderr (journald adds the time)."""

    level: Annotated[
        Literal["debug", "info", "warning", "error"], doc("least severe level printed (-v lowers it to debug)")
    ] = "info"
    timestamps: Annotated[bool, doc("prefix lines with a time (off under journald, which adds its own)")] = False


class RuntimeSettings(Section, frozen=True, kw_only=True):
    """``[runtime]``: the event loop, shutdown and task supervision."""

    loop: Annotated[
        Literal["auto", "uvloop", "asyncio"], doc("event loop: uvloop when importable (auto), or force one")
    ] = "auto"
    shutdown_timeout: Annotated[
        float, doc("time tasks get to finish after SIGTERM/SIGINT (motor STOP, map save)", "s", gt=0, le=600)
    ] = 20.0
    restart_backoff_initial: Annotated[float, doc("first delay before restarting a crashed task", "s", gt=0)] = 0.5
    restart_backoff_max: Annotated[float, doc("longest delay between restarts", "s", gt=0)] = 30.0
    restart_limit: Annotated[
        int, doc("crashes within restart_window after which a task is marked failed", ge=1)
    ] = 5
    restart_window: Annotated[float, doc("window in which crashes are counted", "s", gt=0)] = 60.0
    stall_interval: Annotated[float, doc("period of the loop-stall probe timer", "s", gt=0, le=1)] = 0.05

    def check(self) -> List[str]:
        if self.restart_backoff_max < self.restart_backoff_initial:
            return ["restart_backoff_max: must be >= restart_backoff_initial"]
        return []


class HealthSettings(Section, frozen=True, kw_only=True):
    """``[health]``: status snapshot, systemd notify and watchdog."""

    status_interval: Annotated[float, doc("how often STATUS= and the log summary are refreshed", "s", gt=0)] = 5.0
    stall_limit: Annotated[
        float, doc("a loop stall above this withholds WATCHDOG=1 and counts as unhealthy", "s", gt=0)
    ] = 0.5
    progress_timeout: Annotated[
        float, doc("a critical task silent for longer than this withholds WATCHDOG=1", "s", gt=0)
    ] = 5.0


class BusSettings(Section, frozen=True, kw_only=True):
    """``[bus]``: mailbox depths. Sensor streams use drop-oldest; events keep all up to their depth."""

    sensor_depth: Annotated[int, doc("mailbox depth for sensor topics (policy latest)", "messages", ge=1, le=1024)] = 4
    event_depth: Annotated[int, doc("mailbox depth for event topics (policy all)", "messages", ge=1, le=4096)] = 64
