"""The remote bus of :func:`ecu.comms.bus.open_bus` (spec ``remote[:URL]``): a python-can-remote client with a
bounded connect and shutdown, clear errors and filters fixed at connect time (python-can-remote 0.3.0: each client
gets its own python-can ``virtual`` bus inside the server, so ``receive_own_messages`` and ``can_filters`` are
applied there; ``set_filters()`` afterwards would be silently ignored by can_remote, so this bus raises instead).

``ecu.comms.bus`` imports this module only when a remote bus is opened.
"""

from __future__ import annotations

import base64
import os
import time
from collections.abc import Mapping
from http.client import HTTPConnection
from typing import Any
from urllib.parse import urlparse

import can
from can.exceptions import CanOperationError
from can.typechecking import CanFilters
from can_remote.client import RemoteBus as _RemoteBus
from can_remote.client import RemoteClientProtocol as _RemoteClientProtocol
from can_remote.protocol import RemoteError as _RemoteError
from can_remote.websocket import WebSocket as _WebSocket
from can_remote.websocket import WebsocketClosed as _WebsocketClosed
from can_remote.websocket import get_accept_key as _get_accept_key

from ecu.comms.errors import BusUnavailableError

_PROTOCOLS = ["can.binary+json.v1", "can.json.v1"]


class _BoundedWebSocket(_WebSocket):  # type: ignore[misc]  # can_remote ships no type information
    """can_remote's client websocket with a bounded connect + HTTP upgrade (the original waits forever)."""

    def __init__(self, url: str, timeout_s: float) -> None:
        self._timeout_s = timeout_s
        super().__init__(url, _PROTOCOLS)

    def connect(self, protocols: list[str], headers: Mapping[str, str] | None = None,
                ssl_context: Any = None) -> None:  # same steps as can_remote 0.3.0
        o = urlparse(self.url)
        conn = HTTPConnection(o.netloc, timeout=self._timeout_s)
        key = base64.b64encode(os.urandom(16)).decode()
        hdrs = dict(headers or {})
        hdrs.update({"User-Agent": f"python-can/{can.__version__} (abs ecu.comms)", "Upgrade": "WebSocket",
                     "Connection": "Upgrade", "Sec-WebSocket-Key": key, "Sec-WebSocket-Version": "13",
                     "Sec-WebSocket-Protocol": ",".join(protocols)})
        try:
            conn.request("GET", o.path or "/", headers=hdrs)
            res = conn.getresponse()
        except BaseException:
            conn.close()
            raise
        ok = (res.status == 101 and (res.getheader("Upgrade") or "").lower() == "websocket"
              and res.getheader("Sec-WebSocket-Accept") == _get_accept_key(key)
              and res.getheader("Sec-WebSocket-Protocol") in protocols)
        if not ok or conn.sock is None:
            conn.close()
            raise BusUnavailableError(f"{self.url} answered HTTP {res.status} {res.reason} instead of a "
                                      f"python-can-remote websocket upgrade: is another service on that port?")
        self.protocol = res.getheader("Sec-WebSocket-Protocol")
        self.socket = conn.sock
        self.socket.settimeout(None)  # frames are read after select(); blocking from here on


class RemoteLoopbackBus(_RemoteBus):  # type: ignore[misc]  # can_remote ships no type information
    """python-can-remote client with bounded connect/shutdown, clear errors and creation-time filters."""

    def __init__(self, url: str, *, receive_own_messages: bool = False, can_filters: CanFilters | None = None,
                 connect_timeout_s: float = 5.0, shutdown_timeout_s: float = 2.0, server_hint: str = "") -> None:
        """``url``: a loopback ``ws://host:port/path`` (``ecu.comms.bus.normalise_remote_url``); ``server_hint``:
        how to start its server, the end of a failed connect's message."""
        self._shutdown_timeout_s = shutdown_timeout_s
        self._filters_fixed = False
        try:
            websocket = _BoundedWebSocket(url, connect_timeout_s)
        except ConnectionRefusedError as exc:
            raise BusUnavailableError(f"remote CAN bus: connection to {url} refused (no server listening); "
                                      f"{server_hint}") from exc
        except TimeoutError as exc:
            raise BusUnavailableError(f"remote CAN bus: {url} did not complete the websocket handshake within "
                                      f"{connect_timeout_s} s") from exc
        except OSError as exc:
            raise BusUnavailableError(f"remote CAN bus: cannot connect to {url}: {exc}; {server_hint}") from exc
        config = {"receive_own_messages": bool(receive_own_messages), "can_filters": can_filters}
        try:
            # Sends the bus request; waits at most 5 s for the server's answer (can_remote's own bound).
            self.remote_protocol = _RemoteClientProtocol(config, websocket)
        except BaseException as exc:
            websocket.socket.close()
            if isinstance(exc, (_RemoteError, _WebsocketClosed, OSError)):
                raise BusUnavailableError(f"remote CAN bus at {url} refused the bus request: {exc}") from exc
            raise
        self.socket = websocket.socket
        self.channel_info = self.remote_protocol.channel_info
        self.channel = url
        self.url = url
        can.BusABC.__init__(self, url)
        self._filters_fixed = True

    def set_filters(self, filters: CanFilters | None = None) -> None:
        if self._filters_fixed:
            raise NotImplementedError(
                "the remote bus applies filters in the server at connect time: pass can_filters= to open_bus()"
            )
        super().set_filters(filters)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        try:
            msg: can.Message | None = super().recv(timeout)
            return msg
        except (_WebsocketClosed, OSError) as exc:
            raise CanOperationError(f"remote CAN bus {self.url}: connection lost ({exc})") from exc

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            self.remote_protocol.send_msg(msg)
        except OSError as exc:
            raise CanOperationError(f"remote CAN bus {self.url}: send failed ({exc})") from exc

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        try:
            try:
                self.remote_protocol.close()  # websocket CLOSE + half-close; the server answers CLOSE
            except OSError:
                pass
            deadline = time.monotonic() + self._shutdown_timeout_s
            while (remaining := deadline - time.monotonic()) > 0:
                try:
                    self.remote_protocol.recv(min(remaining, 0.2))  # drain queued frames until CLOSE/EOF
                except _WebsocketClosed:
                    break
                except _RemoteError:
                    continue
                except (OSError, ValueError):
                    break
        finally:
            try:
                self.socket.close()
            except OSError:
                pass
            can.BusABC.shutdown(self)
