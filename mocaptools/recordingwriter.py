"""Writing recorded sessions (FORMAT.md section 1), for the simulator and for tests.

This module owns :class:`RecordingWriter`, which writes a session as ``ros2 bag
record -s mcap`` would: profile ``ros2``, CDR messages, the real ``.msg``
definitions of Image and JointState (:mod:`mocaptools.rosmsg`), chunked and
compressed by the ``mcap`` library, with attachments and metadata. The file
appears whole or not at all. Its low-level :meth:`RecordingWriter.write_message`,
with :func:`~mocaptools.rosmsg.encode_image` and
:func:`~mocaptools.rosmsg.encode_joint_state`, can also write invalid content on
purpose.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .errors import RecordingError
from .files import temporary_beside
from .rosmsg import DEFINITIONS, IMAGE_SCHEMA, JOINT_STATE_SCHEMA, encode_image, encode_joint_state

__all__ = ["RecordingWriter"]

class RecordingWriter:
    """Write a recording as ``ros2 bag record -s mcap`` would.

    The file is written beside ``path`` under a temporary name and renamed to
    ``path`` by :meth:`close`; leaving the ``with`` block by an exception removes
    it, so the output appears whole or not at all.

    Parameters
    ----------
    path : str or Path
        Output ``.mcap`` file.
    compression : {"zstd", "lz4", "none"}
        Chunk compression.
    chunk_size : int
        Chunk size in bytes (uncompressed) before a chunk is closed.
    use_chunking : bool
        Group messages in chunks; if False they go straight into the data section.
    index : bool
        Write the summary section (schemas, channels, statistics and indexes). If
        False the file has no summary at all.

    Examples
    --------
    >>> with RecordingWriter("session.mcap") as writer:  # doctest: +SKIP
    ...     writer.write_image("/cam1/image_raw", 0, np.zeros((528, 512), np.uint8))
    ...     writer.write_joint_state("/stage/joint_states", 0, ["cam1_pan"], [0.1])
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        compression: str = "zstd",
        chunk_size: int = 1 << 20,
        use_chunking: bool = True,
        index: bool = True,
    ):
        from mcap.writer import CompressionType, IndexType, Writer

        kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in kinds:
            raise RecordingError(
                f"Expected compression 'zstd', 'lz4' or 'none' for {path}, got {compression!r}."
            )
        self.path = Path(path)
        fd, self._tmp = temporary_beside(self.path)
        self._file = os.fdopen(fd, "wb")
        options: dict[str, Any] = {}
        if not index:
            options = dict(
                index_types=IndexType.NONE,
                repeat_channels=False,
                repeat_schemas=False,
                use_statistics=False,
                use_summary_offsets=False,
            )
        self._writer = Writer(
            self._file,
            chunk_size=chunk_size,
            compression=kinds[compression],
            use_chunking=use_chunking,
            **options,
        )
        self._writer.start(profile="ros2", library="mocaptools")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._sequence: dict[int, int] = {}
        self._open = True

    # -- context manager
    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def close(self) -> None:
        """Finish the file and move it to ``path``."""
        if not self._open:
            return
        self._open = False
        try:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            os.replace(self._tmp, self.path)
        except BaseException:
            self._file.close()
            self._tmp.unlink(missing_ok=True)
            raise

    def abort(self) -> None:
        """Drop the file being written; ``path`` is left untouched."""
        if not self._open:
            return
        self._open = False
        self._file.close()
        self._tmp.unlink(missing_ok=True)

    # -- low level
    def _channel(self, topic: str, schema_name: str, message_encoding: str) -> int:
        known = self._channels.get(topic)
        if known is not None:
            if known[1] != schema_name:
                raise RecordingError(
                    f"{self.path}: topic {topic!r} was opened with schema {known[1]!r}, "
                    f"got a message of {schema_name!r}."
                )
            return known[0]
        schema_id = self._schemas.get(schema_name)
        if schema_id is None:
            definition = DEFINITIONS.get(schema_name, "")
            schema_id = self._writer.register_schema(
                schema_name, "ros2msg", definition.encode()
            )
            self._schemas[schema_name] = schema_id
        channel_id = self._writer.register_channel(topic, message_encoding, schema_id)
        self._channels[topic] = (channel_id, schema_name)
        self._sequence[channel_id] = 0
        return channel_id

    def write_message(
        self,
        topic: str,
        schema_name: str,
        data: bytes,
        log_time_ns: int,
        *,
        message_encoding: str = "cdr",
    ) -> None:
        """Write an already serialised message (valid or not).

        Parameters
        ----------
        topic : str
            Topic; its channel is created on first use.
        schema_name : str
            Schema of the topic; Image and JointState get their real definitions,
            other names an empty one.
        data : bytes
            Serialised message.
        log_time_ns : int
            MCAP log and publish time.
        message_encoding : str
            Channel message encoding.
        """
        if not self._open:
            raise RecordingError(f"{self.path}: the writer is closed.")
        channel_id = self._channel(topic, schema_name, message_encoding)
        sequence = self._sequence[channel_id]
        self._sequence[channel_id] = sequence + 1
        self._writer.add_message(
            channel_id, int(log_time_ns), data, int(log_time_ns), sequence
        )

    # -- messages
    def write_image(
        self,
        topic: str,
        stamp_ns: int,
        image: np.ndarray,
        *,
        frame_id: str = "",
        encoding: str = "mono8",
        step: int | None = None,
        data: bytes | None = None,
        log_time_ns: int | None = None,
    ) -> None:
        """Write one frame as ``sensor_msgs/msg/Image``.

        Parameters
        ----------
        topic : str
            Image topic, e.g. ``/cam1/image_raw``.
        stamp_ns : int
            Header stamp (mid-exposure time).
        image : ndarray of uint8, shape (height, width)
            Pixels.
        frame_id : str
            Header frame id.
        encoding : str
            Encoding field (not checked).
        step : int, optional
            Row length in bytes, default ``width``; rows are zero padded.
        data : bytes, optional
            Raw ``data`` field instead of the pixels (may be invalid on purpose).
        log_time_ns : int, optional
            MCAP log time; default ``stamp_ns``.
        """
        image = np.asarray(image)
        if image.ndim != 2 or image.dtype != np.uint8:
            raise RecordingError(
                f"{self.path}: topic {topic!r}: expected an image of shape (height, width) "
                f"and dtype uint8, got shape {image.shape} and dtype {image.dtype}."
            )
        message = encode_image(
            stamp_ns, image, encoding=encoding, step=step, data=data, frame_id=frame_id
        )
        self.write_message(
            topic, IMAGE_SCHEMA, message, stamp_ns if log_time_ns is None else log_time_ns
        )

    def write_joint_state(
        self,
        topic: str,
        stamp_ns: int,
        names: Sequence[str],
        position: Any,
        velocity: Any = (),
        effort: Any = (),
        *,
        log_time_ns: int | None = None,
    ) -> None:
        """Write one ``sensor_msgs/msg/JointState``.

        Parameters
        ----------
        topic : str
            Topic, ending in ``joint_states`` (measured) or ``joint_commands``.
        stamp_ns : int
            Header stamp (measurement or command time).
        names : sequence of str, shape (n,)
            Joint names.
        position : array_like of float, shape (n,)
            Positions.
        velocity, effort : array_like of float, shape (n,) or (0,)
            Optional.
        log_time_ns : int, optional
            MCAP log time; default ``stamp_ns``.
        """
        message = encode_joint_state(stamp_ns, list(names), position, velocity, effort)
        self.write_message(
            topic,
            JOINT_STATE_SCHEMA,
            message,
            stamp_ns if log_time_ns is None else log_time_ns,
        )

    def attach(self, name: str, data: bytes, media_type: str = "application/octet-stream") -> None:
        """Add an attachment (e.g. ``rig.json``, ``control_points.csv``)."""
        if not self._open:
            raise RecordingError(f"{self.path}: the writer is closed.")
        self._writer.add_attachment(0, 0, name, media_type, bytes(data))

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Add a metadata record (e.g. ``session`` with ``kind``)."""
        if not self._open:
            raise RecordingError(f"{self.path}: the writer is closed.")
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})
