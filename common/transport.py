"""A station's Zenoh session: publish wire messages, receive samples into a queue.

Zenoh callbacks run on Zenoh's own threads and must never block or do real work
(docs/architecture.md#constraints-the-code-is-built-around), so
every subscription here only copies the sample's key and payload into one :class:`queue.Queue` that the
station's intake thread drains. Publishing encodes with :mod:`common.codec` and tags the sample's
encoding with the message type.
"""

from __future__ import annotations

import contextlib
import queue
import threading
from dataclasses import dataclass
from typing import Any

import zenoh

from common import codec
from common.messages import WireMessage
from common.runner import close_within
from common.zenoh_config import ZenohSettings, open_session


@dataclass(frozen=True)
class Received:
    """One sample as the intake sees it: where it came in and its bytes."""

    key: str
    payload: bytes
    size: int


class Transport:
    """One Zenoh session with queued subscriptions. Use as a context manager or call :meth:`close`."""

    def __init__(
        self, settings: ZenohSettings, *, max_size: int = codec.DEFAULT_MAX_SIZE, close_timeout: float = 5.0
    ) -> None:
        self.settings = settings
        self.max_size = max_size
        self.close_timeout = close_timeout
        self.inbox: queue.Queue[Received | None] = queue.Queue()
        self._session: zenoh.Session | None = open_session(settings)
        self._keep: list[Any] = []
        self._lock = threading.Lock()

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("the transport is closed")
        return self._session

    def subscribe(self, pattern: str) -> None:
        """Queue every sample on ``pattern`` into :attr:`inbox`."""
        inbox = self.inbox

        def on_sample(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            inbox.put(Received(str(sample.key_expr), payload, len(payload)))

        self._keep.append(self.session.declare_subscriber(pattern, on_sample))

    def publish(self, key: str, message: WireMessage) -> int:
        """Encode and put ``message`` on ``key``; returns its size in bytes."""
        data = codec.encode(message, max_size=self.max_size)
        with self._lock:
            self.session.put(key, data, encoding=zenoh.Encoding(codec.encoding_for(message)))
        return len(data)

    def publisher(self, key: str) -> zenoh.Publisher:
        """A declared publisher (for waiting on matching subscribers)."""
        pub = self.session.declare_publisher(key)
        self._keep.append(pub)
        return pub

    def close(self) -> None:
        """Undeclare everything and close the session, giving up after ``close_timeout`` seconds (a close
        over a dead link can block): the process is about to exit anyway."""
        with self._lock:
            session, self._session = self._session, None
        if session is None:
            return
        self.inbox.put(None)
        keep = list(self._keep)

        def _close() -> None:
            for item in keep:
                with contextlib.suppress(Exception):  # best effort at shutdown
                    item.undeclare()
            session.close()

        close_within(_close, self.close_timeout, "the Zenoh session")

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
