"""Publish point clouds as Foxglove ``foxglove.PointCloud`` messages: live over foxglove-sdk's WebSocket server
and/or into an MCAP file.

Each cloud is one message: fields ``x, y, z, intensity`` float32 (16-byte stride; the up-sampled cloud adds
``confidence`` float32, ``ring`` uint16 and ``time`` float32 s from the rotation's start, 28-byte stride), the
caller's ``frame_id``, ``timestamp`` the rotation stamp, an identity pose. The MCAP file is written to a temporary
file beside the output and renamed onto it by :meth:`Publisher.close`, so the output path only ever holds a
complete file.

A failed MCAP write (a full disk, a file-size limit) is raised by the :meth:`Publisher.publish` that hit it, as
a :class:`PublishError` naming the file and the cause; the unfinishable temporary file is deleted by
:meth:`Publisher.close`. foxglove-sdk reports such failures only as log records (logger
``foxglove.log_sink_set``, "error logging message: McapError(...)"), which the publisher collects while its MCAP
file is open.
"""
from __future__ import annotations

import collections
import logging
import os
import re
import threading
from pathlib import Path

import foxglove
import numpy as np
from foxglove.channels import PointCloudChannel
from foxglove.messages import (PackedElementField, PackedElementFieldNumericType, PointCloud, Pose, Quaternion,
                               Timestamp, Vector3)

from flashsr.io import point_records
from flashsr.sources.driver_fields import DenseCloud

DENSE_TOPIC = "/flashsr/points"
SPARSE_TOPIC = "/flashsr/points_sparse"

_TYPES = {"<f4": PackedElementFieldNumericType.Float32, "<u2": PackedElementFieldNumericType.Uint16}


class PublishError(ValueError):
    """The WebSocket server cannot start (port in use, bad host) or the MCAP output cannot be written."""


SINK_LOGGER = "foxglove.log_sink_set"


class _SinkErrors(logging.Handler):
    """Collects foxglove-sdk's reports of failed MCAP writes (their OS error message, e.g. "No space left on
    device"); other records of that logger reach the same handlers as without it."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.reasons: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        if "McapError" not in text:  # as without this handler: the record propagates to the application's handlers,
            if not logging.getLogger(SINK_LOGGER).parent.hasHandlers() and logging.lastResort is not None:
                logging.lastResort.handle(record)  # and where it has none, logging's last resort prints it
            return
        found = re.search(r'message: "([^"]+)"', text)
        self.reasons.append(found.group(1) if found else text.split("McapError", 1)[1].strip("()"))


def point_cloud(points: np.ndarray, frame_id: str, stamp_s: float, *, confidence: bool = False,
                ring: np.ndarray | None = None, time_s: np.ndarray | None = None) -> PointCloud:
    """A ``foxglove.PointCloud`` of ``points`` ``(N, >=4)`` (x, y, z m, intensity; later columns ignored) stamped
    ``stamp_s`` (s since the epoch); with ``confidence`` (an up-sampled cloud) its last column as a fifth field
    ``confidence``; ``ring`` (uint16) and ``time`` (float32 s from the rotation's start) fields where given
    (:func:`flashsr.io.point_records`)."""
    layout, records = point_records(points, confidence, ring, time_s)
    sec = int(np.floor(stamp_s))
    nsec = min(int(round((stamp_s - sec) * 1e9)), 999_999_999)
    return PointCloud(timestamp=Timestamp(sec, nsec), frame_id=frame_id,
                      pose=Pose(position=Vector3(x=0.0, y=0.0, z=0.0),
                                orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                      point_stride=records.dtype.itemsize,
                      fields=[PackedElementField(name=n, offset=o, type=_TYPES[f]) for n, f, o in layout],
                      data=records.tobytes())


class _Subscriptions:
    """A foxglove ``ServerListener`` that counts the WebSocket subscriptions per topic."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.count: collections.Counter[str] = collections.Counter()

    def on_subscribe(self, client: object, channel: "foxglove.websocket.ChannelView") -> None:
        with self.lock:
            self.count[channel.topic] += 1

    def on_unsubscribe(self, client: object, channel: "foxglove.websocket.ChannelView") -> None:
        with self.lock:
            self.count[channel.topic] -= 1


class Publisher:
    """The dense cloud on :data:`DENSE_TOPIC` (and the sparse input on :data:`SPARSE_TOPIC` with ``sparse``) to
    a WebSocket server at ``foxglove=(host, port)`` (port 0: a free one, see :attr:`port`) and/or ``mcap``.

    Uses a foxglove :class:`~foxglove.Context` of its own, so several publishers in one process stay apart.
    """

    def __init__(self, *, mcap: "str | Path | None" = None, foxglove_at: tuple[str, int] | None = None,
                 sparse: bool = False) -> None:
        self.context = foxglove.Context()
        self.mcap = Path(mcap) if mcap is not None else None
        self.server = self._writer = None
        self._subscriptions = _Subscriptions()
        if foxglove_at is not None:
            host, port = foxglove_at
            try:
                self.server = foxglove.start_server(name="flashsr stream", host=host, port=port,
                                                    context=self.context, server_listener=self._subscriptions)
            except RuntimeError as e:
                reason = "port in use" if "in use" in str(e) else str(e).split(": ", 1)[-1]
                raise PublishError(f"--foxglove {host}:{port}: cannot start the WebSocket server "
                                   f"({reason})") from None
        if self.mcap is not None:
            self._temp = self.mcap.with_name(f".{self.mcap.name}.{os.getpid()}.tmp")
            self._errors, self._reported = _SinkErrors(), False
            try:
                self._writer = foxglove.open_mcap(self._temp, allow_overwrite=True, context=self.context)
            except Exception as e:  # noqa: BLE001 - foxglove raises its own error types for I/O problems
                self.close(keep=False)
                raise PublishError(f"--mcap {self.mcap}: cannot write ({e})") from None
            logging.getLogger(SINK_LOGGER).addHandler(self._errors)
        self.dense = PointCloudChannel(DENSE_TOPIC, context=self.context)
        self.sparse = PointCloudChannel(SPARSE_TOPIC, context=self.context) if sparse else None

    @property
    def port(self) -> int | None:
        """The WebSocket server's port (None without a server)."""
        return self.server.port if self.server is not None else None

    def subscribers(self, topic: str = DENSE_TOPIC) -> int:
        """How many WebSocket clients are subscribed to ``topic`` now."""
        with self._subscriptions.lock:
            return self._subscriptions.count[topic]

    def publish(self, dense: "np.ndarray | DenseCloud", sparse: np.ndarray, frame_id: str, stamp_s: float) -> None:
        """Log one rotation: ``dense`` ``(M, >=5)`` up-sampled points (the last column their confidence), or a
        :class:`~flashsr.sources.driver_fields.DenseCloud` (adds ``ring`` and ``time``) and, when enabled,
        ``sparse`` ``(N, >=4)`` points."""
        if isinstance(dense, DenseCloud):
            self.dense.log(point_cloud(dense.points, frame_id, stamp_s, confidence=True, ring=dense.ring,
                                       time_s=dense.time_s))
        else:
            self.dense.log(point_cloud(dense, frame_id, stamp_s, confidence=True))
        if self.sparse is not None:
            self.sparse.log(point_cloud(sparse, frame_id, stamp_s))
        if self._writer is not None and self._errors.reasons and not self._reported:
            self._reported = True
            raise PublishError(f"--mcap {self.mcap}: cannot write ({self._errors.reasons[0]}); the unfinished "
                               "file is deleted")

    def close(self, keep: bool = True) -> None:
        """Finish the MCAP file and move it onto the output (``keep=False``: delete it), stop the server.
        Safe to call twice. A file that cannot be finished is deleted, and :class:`PublishError` raised unless
        :meth:`publish` already raised it."""
        failed = self._finish_mcap(keep) if self._writer is not None else None
        if self.server is not None:
            self.server.stop()
            self.server = None
        if failed is not None and not self._reported:
            self._reported = True
            raise PublishError(f"--mcap {self.mcap}: cannot finish the file ({failed}); the unfinished file is "
                               "deleted")

    def _finish_mcap(self, keep: bool) -> str | None:
        """Close the MCAP writer and rename its file onto the output (delete it if ``not keep`` or it failed);
        the first write failure, or None."""
        writer, self._writer = self._writer, None
        try:
            writer.close()
        except RuntimeError as e:  # foxglove's FoxgloveError: the file cannot be finished
            self._errors.reasons.append(str(e).split(": ", 1)[-1])
        logging.getLogger(SINK_LOGGER).removeHandler(self._errors)
        if keep and not self._errors.reasons:
            os.replace(self._temp, self.mcap)
            return None
        self._temp.unlink(missing_ok=True)
        return self._errors.reasons[0] if keep and self._errors.reasons else None
