"""MCAP output of a run: JSON-encoded channels with JSON schemas, written atomically.

Each stage output goes to its own topic (`/sutm/<stage>/...`) with full numeric data; the 3D
scene goes to `/scene/...` topics with Foxglove's well-known schemas. The file is written to a
temporary name in the output directory and renamed into place only after `finish()`, so a failed
or interrupted run never leaves a half-written file under the final name. Messages are streamed
(chunked, zstd) so memory does not grow with the flight length.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from . import foxglove

PROFILE = "sutm"
FORMAT_VERSION = "1"


def _clean(obj):
    """JSON-safe copy: numpy to lists, non-finite floats to None."""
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


def encode(obj) -> bytes:
    return json.dumps(_clean(obj), separators=(",", ":"), allow_nan=False).encode()


class RunWriter:
    """Streams one run's MCAP file; use as a context manager (rename on success, delete on error)."""

    def __init__(self, final_path: Path):
        self.final_path = Path(final_path)
        self.final_path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.final_path.name}.pid{os.getpid()}.", suffix=".partial",
                                   dir=self.final_path.parent)
        self.tmp_path = Path(tmp)
        _make_readable(self.tmp_path)
        self._file = os.fdopen(fd, "wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="sutm")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._done = False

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
                schema = foxglove.SCHEMAS.get(name) or {"title": name, "type": "object"}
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
        """Log `message` at simulation time t [s] (log and publish time = t in ns)."""
        cid = self.channel(topic, schema_name or "sutm." + topic.strip("/").replace("/", "."), schema)
        ns = int(round(t * 1e9))
        self._writer.add_message(channel_id=cid, log_time=ns, publish_time=ns, data=encode(message))

    def metadata(self, name: str, values: dict[str, str]) -> None:
        self._writer.add_metadata(name=name, data={k: str(v) for k, v in values.items()})

    def attachment(self, name: str, media_type: str, data: bytes) -> None:
        self._writer.add_attachment(create_time=0, log_time=0, name=name, media_type=media_type, data=data)

    def close(self) -> Path:
        """Finish the file and move it into place."""
        if not self._done:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            os.replace(self.tmp_path, self.final_path)
            self._done = True
        return self.final_path

    def abort(self) -> None:
        """Discard the partial file."""
        if not self._done:
            try:
                self._file.close()
            finally:
                self.tmp_path.unlink(missing_ok=True)
                self._done = True


def _make_readable(path: Path) -> None:
    """mkstemp creates 0600 files; give the output the usual umask-derived mode."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def write_json_atomic(path: Path, obj) -> None:
    """Write a JSON file via a temporary file and rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.pid{os.getpid()}.", suffix=".partial", dir=path.parent)
    _make_readable(Path(tmp))
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(_clean(obj), f, indent=2, allow_nan=False)
            f.write("\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_text_atomic(path: Path, text: str) -> None:
    """Write a text file via a temporary file and rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.pid{os.getpid()}.", suffix=".partial", dir=path.parent)
    _make_readable(Path(tmp))
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
