"""Live view: every episode a RunWriter records is also streamed to a running Foxglove app,
over the WebSocket server of Foxglove's SDK (optional extra ``pip install 'arm26[live]'``,
``foxglove-sdk``), on the same topics with the same schemas and messages as the file.

``python -m arm26.run --live`` calls :func:`enable`; then open Foxglove and connect to
``ws://localhost:8765`` (*Open connection*, Foxglove WebSocket).
"""

from __future__ import annotations

from collections.abc import Iterable

#: The sink of every RunWriter opened from now on (None: no live view).
SINK: LiveSink | None = None


class LiveSink:
    """A Foxglove WebSocket server with one channel per run-file topic."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765):
        try:
            import foxglove
        except ImportError:
            raise RuntimeError("--live needs Foxglove's SDK: pip install 'arm26[live]' "
                               "(foxglove-sdk)") from None
        self._fox, self._context = foxglove, foxglove.Context()
        self.server = foxglove.start_server(name="arm26", host=host, port=port,
                                            context=self._context)
        self.port = self.server.port
        self._channels: dict = {}

    def start(self, channels: dict) -> None:
        """Advertise the run file's channels (once)."""
        from .schemas import schema_bytes

        for topic, (name, encoding, schema, message_encoding) in channels.items():
            if topic not in self._channels:
                self._channels[topic] = self._fox.Channel(
                    topic, message_encoding=message_encoding, context=self._context,
                    schema=self._fox.Schema(name=name, encoding=encoding,
                                            data=schema_bytes(schema)))

    def log(self, messages: Iterable[tuple[str, int, bytes]]) -> None:
        """Send (topic, log time, data) messages."""
        for topic, t, data in messages:
            self._channels[topic].log(data, log_time=t)


def enable(host: str = "127.0.0.1", port: int = 8765) -> LiveSink:
    """Stream every RunWriter opened from now on (RuntimeError without foxglove-sdk)."""
    global SINK
    if SINK is None:
        SINK = LiveSink(host, port)
    return SINK


def disable() -> None:
    """Stop the server (if any)."""
    global SINK
    if SINK is not None:
        SINK.server.stop()
        SINK = None
