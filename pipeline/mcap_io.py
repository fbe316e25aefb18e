"""MCAP output of a run: JSON-encoded channels with JSON schemas, created exclusively.

Each stage output goes to its own topic (`/sutm/<stage>/...`) with full numeric data; the 3D
scene goes to `/scene/...` topics with Foxglove's well-known schemas. Topic names, the `/sutm/*`
schemas, the profile and the format version are the run-file contract (`pipeline/runfile.py`).
A run writes its files into a private staging directory (`pipeline/output_set.py`), so
`RunWriter(path, staged=True)` creates `path` itself (O_EXCL, O_NOFOLLOW); without `staged` the
file goes to a unique temporary name beside `path`, renamed into place by `close()`. Messages are
streamed (chunked, zstd, chunk and data-section CRCs) so memory does not grow with the flight.
"""

from __future__ import annotations

import json
import math
import os
import secrets
from pathlib import Path

import msgspec
import numpy as np
from mcap.writer import CompressionType, Writer

from . import foxglove
from .jsonenc import encode
from .runfile import FORMAT_RECORD, FORMAT_VERSION, LIBRARY, PROFILE, SCHEMAS

def _clean(obj):
    """JSON-safe copy: numpy to lists, non-finite floats to None (summary.json's reference rule)."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind == "f" and not np.all(np.isfinite(obj)):
            return _clean(obj.tolist())
        return obj.tolist()
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


# `Raw` embeds pre-encoded JSON (pipeline/foxglove.py); `encode` is pipeline/jsonenc.py's.
Raw = msgspec.Raw


def create_exclusive(path: Path, mode: int = 0o666):
    """A new file opened for binary writing: O_CREAT|O_EXCL|O_NOFOLLOW (never an existing name or a
    symlink), mode from the umask."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    fd = os.open(path, flags, mode)
    return os.fdopen(fd, "wb")


def _temp_beside(path: Path) -> Path:
    return path.with_name(f".{path.name}.pid{os.getpid()}.{secrets.token_hex(6)}.partial")


class RunWriter:
    """Streams one run's MCAP file; use as a context manager (finish on success, delete on error)."""

    def __init__(self, final_path: Path, staged: bool = False):
        self.final_path = Path(final_path)
        if not staged:
            self.final_path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp_path = self.final_path if staged else _temp_beside(self.final_path)
        self._staged = staged
        self._file = create_exclusive(self.tmp_path)
        self._done = False
        try:
            self._writer = Writer(self._file, compression=CompressionType.ZSTD, enable_data_crcs=True)
            self._writer.start(profile=PROFILE, library=LIBRARY)
            self._writer.add_metadata(name=FORMAT_RECORD, data={"format_version": FORMAT_VERSION})
        except BaseException:
            self.abort()
            raise
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}

    def __enter__(self) -> "RunWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def _schema_id(self, name: str, schema: dict | None) -> int:
        if name not in self._schemas:
            if schema is None:
                schema = foxglove.SCHEMAS.get(name) or SCHEMAS.get(name) or {"title": name, "type": "object"}
            self._schemas[name] = self._writer.register_schema(
                name=name, encoding="jsonschema", data=json.dumps(schema).encode())
        return self._schemas[name]

    def channel(self, topic: str, schema_name: str, schema: dict | None = None) -> int:
        if topic not in self._channels:
            sid = self._schema_id(schema_name, schema)
            self._channels[topic] = self._writer.register_channel(topic=topic, message_encoding="json",
                                                                  schema_id=sid)
        return self._channels[topic]

    def write(self, topic: str, t: float, message: dict, schema_name: str | None = None,
              schema: dict | None = None) -> None:
        """Log `message` (a JSON-able object, or its encoded bytes) at simulation time t [s] (log and
        publish time = t in ns)."""
        cid = self.channel(topic, schema_name or "sutm." + topic.strip("/").replace("/", "."), schema)
        ns = int(round(t * 1e9))
        data = message if isinstance(message, bytes) else encode(message)
        self._writer.add_message(channel_id=cid, log_time=ns, publish_time=ns, data=data)

    def metadata(self, name: str, values: dict[str, str]) -> None:
        self._writer.add_metadata(name=name, data={k: str(v) for k, v in values.items()})

    def attachment(self, name: str, media_type: str, data: bytes) -> None:
        self._writer.add_attachment(create_time=0, log_time=0, name=name, media_type=media_type, data=data)

    def close(self) -> Path:
        """Finish the file (fsync) and, unless staged, move it into place; on any error delete it."""
        if not self._done:
            try:
                self._writer.finish()
                self._file.flush()
                os.fsync(self._file.fileno())
                self._file.close()
                if not self._staged:
                    os.replace(self.tmp_path, self.final_path)
            except BaseException:
                self.abort()
                raise
            self._done = True
        return self.final_path

    def abort(self) -> None:
        """Discard the partial file (closing it may fail on a full disk: the file goes anyway)."""
        if not self._done:
            self._done = True
            try:
                self._file.close()
            except OSError:
                pass
            finally:
                self.tmp_path.unlink(missing_ok=True)


def write_bytes_new(path: Path, data: bytes) -> None:
    """Write a new file (exclusive, no symlink following) and fsync it; delete it on any error."""
    path = Path(path)
    f = create_exclusive(path)
    try:
        with f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        path.unlink(missing_ok=True)
        raise


def json_bytes(obj) -> bytes:
    """summary.json's text: indented, non-finite floats as null."""
    return (json.dumps(_clean(obj), indent=2, allow_nan=False) + "\n").encode()
