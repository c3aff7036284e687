"""The control socket: newline-delimited JSON over a UNIX stream socket (mode 0660). No TCP.

Request:  ``{"cmd": "map.start", "args": {...}, "id": 7}``  (``args`` and ``id`` optional)
Reply:    ``{"ok": true, "result": ..., "id": 7}``  or  ``{"ok": false, "error": "...", "id": 7}``

It is the hook for the CLI and any future UI. A malformed, unknown or oversized request gets an error
reply (an oversized one also closes that connection, since its framing is lost); it never crashes the
service. Handlers are registered by tasks and devices with :meth:`ControlServer.register`.

Connections are limited (``max_clients``), so a connection that sends no complete request, or leaves a
reply unread, for ``idle_timeout`` seconds is closed: clients that connect and say nothing cannot lock
the CLI out for longer than that. The CLI connects, asks once and leaves. The button devices need no
slot: they run the same handlers in-process with :meth:`ControlServer.call`.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import socket
import stat
from pathlib import Path
from typing import Any, Awaitable, Callable, Dict, Optional

from runtime.aio import wait_for
from runtime.settings.core import ControlSettings

log = logging.getLogger("scout.control")

Handler = Callable[[Dict[str, Any]], Awaitable[Any]]


class CommandError(Exception):
    """Raised by a handler to send a clean error reply (no traceback in the log)."""


_DEFAULTS = ControlSettings()


class ControlServer:
    def __init__(
        self,
        path: str,
        max_request_bytes: int = _DEFAULTS.max_request_bytes,
        max_clients: int = _DEFAULTS.max_clients,
        idle_timeout: float = _DEFAULTS.idle_timeout,
    ) -> None:
        self.path = path
        self.max_request_bytes = max_request_bytes
        self.max_clients = max_clients
        self.idle_timeout = idle_timeout
        self.idle_closed = 0  # connections closed by idle_timeout
        self.handlers: Dict[str, Handler] = {}
        self._server: Optional[asyncio.AbstractServer] = None
        self._clients = 0
        self.requests = 0
        self.errors = 0
        self.register("ping", self._ping)
        self.register("help", self._help)

    def register(self, name: str, handler: Handler) -> None:
        if name in self.handlers:
            raise ValueError(f"control command {name!r} registered twice")
        self.handlers[name] = handler

    async def call(self, cmd: str, args: Optional[Dict[str, Any]] = None) -> Any:
        """Run a command in-process (buttons, tests); raises CommandError like a failed request."""
        handler = self.handlers.get(cmd)
        if handler is None:
            raise CommandError(f"unknown command {cmd!r}")
        return await handler(args or {})

    async def _ping(self, args: Dict[str, Any]) -> str:
        return "pong"

    async def _help(self, args: Dict[str, Any]) -> Any:
        return sorted(self.handlers)

    async def start(self) -> None:
        p = Path(self.path)
        p.parent.mkdir(parents=True, exist_ok=True)
        if p.exists() or p.is_symlink():
            if not stat.S_ISSOCK(p.lstat().st_mode):
                raise RuntimeError(f"control.socket: {p} exists and is not a socket; refusing to replace it")
            if _socket_alive(str(p)):
                raise RuntimeError(f"control.socket: {p} is in use by another running Scout")
            p.unlink()
        old = os.umask(0o117)  # the socket is born 0660, never briefly world-writable
        try:
            self._server = await asyncio.start_unix_server(
                self._client, path=str(p), limit=self.max_request_bytes + 1
            )
        finally:
            os.umask(old)
        os.chmod(p, 0o660)
        log.info("control socket listening on %s", p)

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None
            try:
                os.unlink(self.path)
            except OSError:
                pass

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self._clients >= self.max_clients:
            await self._reply(writer, {"ok": False, "error": "too many control connections"})
            writer.close()
            return
        self._clients += 1
        try:
            while True:
                try:
                    line = await wait_for(reader.readuntil(b"\n"), self.idle_timeout)
                except asyncio.TimeoutError:
                    self.idle_closed += 1
                    log.debug("control connection idle for %g s: closed", self.idle_timeout)
                    await self._reply(
                        writer, {"ok": False, "error": f"no request for {self.idle_timeout:g} s: closing"}
                    )
                    break
                except asyncio.IncompleteReadError as e:
                    if e.partial.strip():
                        await self._reply(writer, await self.handle_line(e.partial))
                    break
                except asyncio.LimitOverrunError:
                    self.errors += 1
                    await self._reply(
                        writer, {"ok": False, "error": f"request longer than {self.max_request_bytes} bytes"}
                    )
                    break
                if not line.strip():
                    continue
                if not await self._reply(writer, await self.handle_line(line)):
                    break
        except (ConnectionError, OSError):
            pass
        finally:
            self._clients -= 1
            try:
                writer.close()
            except Exception:  # pragma: no cover
                pass

    async def _reply(self, writer: asyncio.StreamWriter, reply: Dict[str, Any]) -> bool:
        """Send one reply; False when the client has not read it within idle_timeout (it holds a slot)."""
        writer.write(encode_reply(reply))
        try:
            await wait_for(writer.drain(), self.idle_timeout)
        except asyncio.TimeoutError:
            self.idle_closed += 1
            return False
        return True

    async def handle_line(self, line: bytes) -> Dict[str, Any]:
        """Turn one request line into its reply (used by the socket and by tests)."""
        self.requests += 1
        if len(line) > self.max_request_bytes:
            self.errors += 1
            return {"ok": False, "error": f"request longer than {self.max_request_bytes} bytes"}
        try:
            req = json.loads(line)
        except (ValueError, UnicodeDecodeError, RecursionError) as e:  # RecursionError: "[[[[..." nested too deep
            self.errors += 1
            return {"ok": False, "error": f"malformed JSON: {e}"}
        if not isinstance(req, dict) or not isinstance(req.get("cmd"), str):
            self.errors += 1
            return {"ok": False, "error": 'a request is a JSON object with a string "cmd"'}
        rid = req.get("id")
        args = req.get("args", {})
        if not isinstance(args, dict):
            self.errors += 1
            return _with_id({"ok": False, "error": '"args" must be an object'}, rid)
        handler = self.handlers.get(req["cmd"])
        if handler is None:
            self.errors += 1
            return _with_id(
                {"ok": False, "error": f"unknown command {req['cmd']!r} (try \"help\")"}, rid
            )
        try:
            result = await handler(args)
        except CommandError as e:
            self.errors += 1
            return _with_id({"ok": False, "error": str(e)}, rid)
        except Exception as e:  # noqa: BLE001 - a bad handler must not kill the connection
            self.errors += 1
            log.exception("control command %s failed", req["cmd"])
            return _with_id({"ok": False, "error": f"{type(e).__name__}: {e}"}, rid)
        return _with_id({"ok": True, "result": result}, rid)


def _with_id(reply: Dict[str, Any], rid: Any) -> Dict[str, Any]:
    if rid is not None:
        reply["id"] = rid
    return reply


def encode_reply(reply: Dict[str, Any]) -> bytes:
    """JSON line for a reply; structs and arrays become builtins, non-finite floats become null."""
    # Deferred: runtime.wire pulls in numpy and every message type; only the server side encodes
    # replies, and the CLI clients import this module for `request` alone.
    from runtime.wire import to_builtins

    try:
        return json.dumps(to_builtins(reply), allow_nan=False).encode() + b"\n"
    except (TypeError, ValueError) as e:
        log.error("cannot encode control reply: %s", e)
        err = {"ok": False, "error": f"reply could not be encoded: {e}"}
        if "id" in reply:
            err["id"] = reply["id"]
        return json.dumps(err, default=str).encode() + b"\n"


def _socket_alive(path: str) -> bool:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(0.5)
    try:
        s.connect(path)
        return True
    except OSError:
        return False
    finally:
        s.close()


class ControlClientError(Exception):
    """The service could not be reached or answered with an error; the message says which."""


def request(path: str, cmd: str, args: Optional[Dict[str, Any]] = None, timeout: float = 10.0) -> Any:
    """Blocking client used by the CLI: send one request, return ``result`` or raise."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout)
    try:
        try:
            s.connect(path)
        except FileNotFoundError:
            raise ControlClientError(
                f"no Scout service is running (control socket {path} does not exist)"
            ) from None
        except ConnectionRefusedError:
            raise ControlClientError(
                f"no Scout service is running (nothing listens on {path}; stale socket?)"
            ) from None
        except PermissionError:
            raise ControlClientError(
                f"permission denied on {path} (join the service's group, or use sudo)"
            ) from None
        try:
            s.sendall(json.dumps({"cmd": cmd, "args": args or {}}).encode() + b"\n")
        except (BrokenPipeError, ConnectionResetError):
            pass  # the service answered and closed first ("too many control connections"): read that
        buf = b""
        while not buf.endswith(b"\n"):
            try:
                chunk = s.recv(65536)
            except ConnectionResetError:
                break
            if not chunk:
                break
            buf += chunk
    except socket.timeout:
        raise ControlClientError(f"the service did not answer within {timeout:g} s") from None
    finally:
        s.close()
    if not buf:
        raise ControlClientError("the service closed the connection without answering")
    reply = json.loads(buf)
    if not reply.get("ok"):
        raise ControlClientError(reply.get("error", "unknown error"))
    return reply.get("result")
