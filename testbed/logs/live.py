"""Live view: the messages of a run, as they are written, served to the Foxglove app.

:class:`LiveServer` is a Foxglove WebSocket server (``foxglove-sdk``, the optional extra
``live``: ``pip install 'testbed[live]'``) that :class:`testbed.logs.writer.McapLogger` mirrors
every message to: the same topics, schemas (the same bytes) and message encodings as the MCAP
file, with the simulation time as log time. It listens on loopback by default; the app connects
to ``ws://127.0.0.1:<port>`` (*Open connection -> Foxglove WebSocket*).

- Messages go only to clients subscribed at the time. The messages written once (the static
  scene and the car on ``/scene``, the lidar mount on ``/tf``) are *latched*: the last one of
  each key is sent again to a client that subscribes later (see :meth:`LiveServer.write`).
- The server advertises the ``time`` capability and broadcasts the simulation time, so the
  app's clock is the run's clock (a run usually goes faster than real time).
- A slow client loses the oldest data messages (the SDK's backlog), never the run.
"""

from __future__ import annotations

import threading
from typing import Any, NamedTuple

from testbed.errors import LogError

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
#: Simulation-time broadcasts at most this often (ns of simulation time).
TIME_BROADCAST_NS = 20_000_000


class LiveAddress(NamedTuple):
    """Where the live server listens (picklable, so a worker process can be told)."""

    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT

    def __str__(self) -> str:
        return f"{self.host}:{self.port}"


def parse_live_address(text: str | int | None) -> LiveAddress:
    """``"8765"``, ``"127.0.0.1:8765"``, ``":8765"`` or an int -> :class:`LiveAddress`.

    Raises:
        LogError: not a port in 0..65535 (0: any free port).
    """
    if text is None or text == "":
        return LiveAddress()
    raw = str(text)
    host, _, port_text = raw.rpartition(":")
    try:
        port = int(port_text)
    except ValueError:
        raise LogError(f"live address {raw!r}: the port must be an integer") from None
    if not 0 <= port <= 65535:
        raise LogError(f"live address {raw!r}: port {port} is not in 0..65535")
    return LiveAddress(host or DEFAULT_HOST, port)


def _import_foxglove() -> Any:
    try:
        import foxglove
        from foxglove.websocket import Capability
    except ImportError:
        raise LogError("live streaming needs foxglove-sdk: pip install 'testbed[live]' "
                       "(or: pip install 'foxglove-sdk>=0.30,<1')") from None
    return foxglove, Capability


class _Listener:
    """Server callbacks (on the server's thread): only remember who subscribed to what."""

    def __init__(self, owner: LiveServer) -> None:
        self._owner = owner

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self._owner._subscribed(channel.topic)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        return None


class LiveServer:
    """A Foxglove WebSocket server fed by :class:`~testbed.logs.writer.McapLogger`.

    Args:
        host: interface to listen on (default loopback only).
        port: TCP port; 0 picks a free one (see :attr:`port`).
        name: the server name the app shows.

    Raises:
        LogError: foxglove-sdk is not installed, or the port cannot be bound.
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *,
                 name: str = "testbed") -> None:
        foxglove, capability = _import_foxglove()
        self._foxglove = foxglove
        self.host = host
        # A context of its own: its channels go to this server only (not to the SDK's global
        # context, which other code in the process may log to).
        self._context = foxglove.Context()
        self._lock = threading.Lock()
        self._channels: dict[str, Any] = {}
        self._latched: dict[tuple[str, str], tuple[int, bytes]] = {}
        self._resend: set[str] = set()
        self._last_time_ns = -1
        self._last_broadcast_ns = -TIME_BROADCAST_NS
        self._closed = False
        try:
            self._server = foxglove.start_server(
                name=name, host=host, port=port, context=self._context,
                capabilities=[capability.Time], server_listener=_Listener(self),
            )
        except Exception as exc:  # FoxgloveError (a RuntimeError): e.g. port in use
            raise LogError(f"cannot start the live Foxglove server on {host}:{port}: "
                           f"{exc}") from None
        self.port: int = self._server.port

    @property
    def address(self) -> LiveAddress:
        return LiveAddress(self.host, self.port)

    @property
    def url(self) -> str:
        """What to open in the Foxglove app (Foxglove WebSocket connection)."""
        return f"ws://{self.host}:{self.port}"

    @property
    def topics(self) -> list[str]:
        return list(self._channels)

    # -- called by McapLogger -------------------------------------------------------------
    def add_channel(self, topic: str, message_encoding: str, schema_name: str,
                    schema_encoding: str, schema_data: bytes) -> None:
        """Advertise ``topic`` (idempotent per topic) with the log's schema bytes."""
        if self._closed or topic in self._channels:
            return
        schema = self._foxglove.Schema(name=schema_name, encoding=schema_encoding,
                                       data=bytes(schema_data))
        self._channels[topic] = self._foxglove.Channel(
            topic, schema=schema, message_encoding=message_encoding, context=self._context)

    def write(self, topic: str, log_time_ns: int, data: bytes,
              latch: str | None = None) -> None:
        """Send one message (already encoded) on ``topic``. With ``latch``, it is also kept as
        the last message of ``(topic, latch)`` and re-sent to each later subscriber."""
        if self._closed:
            return
        channel = self._channels.get(topic)
        if channel is None:
            raise LogError(f"live: no channel {topic}; add_channel() first")
        if self._resend:
            self._flush_latched()
        if latch is not None:
            self._latched[(topic, latch)] = (log_time_ns, data)
        channel.log(data, log_time=log_time_ns)
        if log_time_ns > self._last_time_ns:
            self._last_time_ns = log_time_ns
            if log_time_ns - self._last_broadcast_ns >= TIME_BROADCAST_NS:
                self._last_broadcast_ns = log_time_ns
                self._server.broadcast_time(log_time_ns)

    def _subscribed(self, topic: str) -> None:
        with self._lock:
            self._resend.add(topic)

    def _flush_latched(self) -> None:
        with self._lock:
            topics, self._resend = self._resend, set()
        for (topic, _key), (ns, data) in list(self._latched.items()):
            if topic in topics:
                self._channels[topic].log(data, log_time=ns)

    def flush(self) -> None:
        """Re-send the latched messages to the clients that subscribed since the last write
        (writes do it too)."""
        if not self._closed and self._resend:
            self._flush_latched()

    def close(self) -> None:
        """Stop the server (clients are disconnected); idempotent."""
        if self._closed:
            return
        self._closed = True
        for channel in self._channels.values():
            channel.close()
        self._server.stop()

    def __enter__(self) -> LiveServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
