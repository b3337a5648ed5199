"""Live view: every episode a RunWriter records is also streamed to a running Foxglove app,
over the WebSocket server of Foxglove's SDK (optional extra ``pip install 'arm26[live]'``,
``foxglove-sdk``). Same topics, schemas and messages as the file.

``python -m arm26.run --live`` calls :func:`enable`; then open Foxglove and connect to
``ws://localhost:8765`` (*Open connection*, Foxglove WebSocket).
"""

from __future__ import annotations

from collections.abc import Iterable

_SINK: LiveSink | None = None


class LiveSink:
    """A Foxglove WebSocket server with one channel per run-file topic."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765):
        try:
            import foxglove
        except ImportError:
            raise RuntimeError("--live needs Foxglove's SDK: pip install 'arm26[live]' "
                               "(foxglove-sdk)") from None
        self._fox = foxglove
        self._context = foxglove.Context()
        self.server = foxglove.start_server(name="arm26", host=host, port=port,
                                            context=self._context)
        self.port = self.server.port
        self._channels: dict = {}

    def start(self, channels: dict, run_message: bytes) -> None:
        """Advertise the run file's channels (once) and send its /arm26/run message."""
        fox = self._fox
        for topic, (name, encoding, schema, message_encoding) in channels.items():
            if topic not in self._channels:
                from .schemas import schema_bytes
                self._channels[topic] = fox.Channel(
                    topic, message_encoding=message_encoding, context=self._context,
                    schema=fox.Schema(name=name, encoding=encoding, data=schema_bytes(schema)))
        self.log([("/arm26/run", [0], [run_message])])

    def log(self, messages: Iterable[tuple[str, list[int], list]]) -> None:
        """Send (topic, log times, payloads: bytes or uint8 rows) groups."""
        for topic, times, payloads in messages:
            channel = self._channels[topic]
            for t, data in zip(times, payloads, strict=True):
                channel.log(bytes(data), log_time=int(t))

    def stop(self) -> None:
        self.server.stop()


def enable(host: str = "127.0.0.1", port: int = 8765) -> LiveSink:
    """Stream every RunWriter opened from now on (RuntimeError without foxglove-sdk)."""
    global _SINK
    if _SINK is None:
        _SINK = LiveSink(host, port)
    return _SINK


def disable() -> None:
    """Stop the server (if any)."""
    global _SINK
    if _SINK is not None:
        _SINK.stop()
        _SINK = None


def sink() -> LiveSink | None:
    """The live sink, if :func:`enable` was called."""
    return _SINK
