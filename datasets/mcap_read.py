"""Reading an MCAP export back (``datasets import-mcap``): bounded, checked, one line per problem."""

from __future__ import annotations

import dataclasses
import json
import struct
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .mcap_schema import (
    _DTYPES,
    COLUMNS,
    FORMAT,
    METADATA_NAME,
    STEP_SCHEMA_NAME,
    STEP_TOPIC,
    McapFormatError,
    _check_record,
    _FieldError,
)

if TYPE_CHECKING:  # pragma: no cover - typing only
    import pandas as pd


def _one_line(exc: BaseException) -> str:
    """A library exception as one short line."""
    from mcap.exceptions import EndOfFile, InvalidMagic, RecordLengthLimitExceeded

    if isinstance(exc, InvalidMagic):
        return "not an MCAP file (bad magic bytes)"
    if isinstance(exc, RecordLengthLimitExceeded):  # the limit is the file's size
        return f"corrupt MCAP file ({str(exc).replace('exceeds limit', 'is longer than the file,')} bytes)"
    if isinstance(exc, (EndOfFile, struct.error)):  # struct.error: a short read of a fixed-size field
        return "the file ends early (truncated MCAP file)"
    text = " ".join(str(exc).split())[:200]
    return f"corrupt MCAP file ({type(exc).__name__}{': ' + text if text else ''})"


MCAP_MAGIC = b"\x89MCAP0\r\n"
"""The bytes every MCAP file starts and ends with (MCAP specification, version 0)."""
MAX_CHUNK_BYTES = 64 << 20
"""Largest uncompressed chunk read (the exporter's are about 1 MiB): a chunk that claims more, or that
decompresses to more, is refused before the memory is allocated."""
MAX_EXPANSION = 64
"""Most bytes all chunks together may decompress to, per byte of the file (the exporter's zstd files
expand about 9x), plus one chunk: a small file cannot make the reader hold gigabytes."""
CHUNK_COMPRESSIONS = ("", "zstd", "lz4")
"""Chunk compressions read (the MCAP specification's)."""


def _bounded_records(path: Path, stream: Any) -> Any:
    """The file's records in order, chunks decompressed within :data:`MAX_CHUNK_BYTES` and the budget."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader, breakup_chunk

    size = path.stat().st_size
    budget = MAX_EXPANSION * size + MAX_CHUNK_BYTES
    reader = StreamReader(stream, validate_crcs=True, emit_chunks=True, record_size_limit=max(size, 1))
    for number, record in enumerate(reader.records):
        if not isinstance(record, Chunk):
            yield record
            continue
        raw = _decompress(path, number, record, min(MAX_CHUNK_BYTES, budget))
        budget -= len(raw)
        yield from breakup_chunk(dataclasses.replace(record, compression="", data=raw), validate_crc=True)


def _decompress(path: Path, number: int, chunk: Any, limit: int) -> bytes:
    """A chunk's bytes, refused past ``limit`` or unless they are exactly the size its header claims."""
    where = f"{path}: chunk record {number}"
    if chunk.compression not in CHUNK_COMPRESSIONS:
        raise McapFormatError(f"{where} uses compression {chunk.compression!r}, which this reader does not "
                              f"read ({', '.join(c or 'none' for c in CHUNK_COMPRESSIONS)})")
    if chunk.uncompressed_size > limit:
        raise McapFormatError(f"{where} claims {chunk.uncompressed_size:,} bytes uncompressed, more than the "
                              f"{limit:,} this reader accepts (MAX_CHUNK_BYTES, MAX_EXPANSION x the file)")
    try:
        if chunk.compression == "zstd":
            import zstandard

            reader = zstandard.ZstdDecompressor().stream_reader(chunk.data, read_across_frames=True)
            raw = bytearray()
            while len(raw) <= limit:
                piece = reader.read(1 << 20)
                if not piece:
                    break
                raw += piece
        elif chunk.compression == "lz4":
            import lz4.frame

            raw = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=limit + 1)
        else:
            raw = chunk.data
    except Exception as exc:  # noqa: BLE001 - any decoder failure means a corrupt chunk
        raise McapFormatError(f"{where} does not decompress ({_one_line(exc)})") from None
    if len(raw) != chunk.uncompressed_size:
        more = "more than" if len(raw) > chunk.uncompressed_size else ""
        raise McapFormatError(f"{where} decompresses to {more} {len(raw):,} bytes, not the "
                              f"{chunk.uncompressed_size:,} its header claims".replace("  ", " "))
    return bytes(raw)


def _read_file(path: Path) -> tuple[dict[int, Any], list[tuple[int, bytes]], dict[str, str] | None]:
    """Read every record of an MCAP file, in file order, validating its structure and CRCs.

    Returns:
        The step channels by id (with their schema, or ``None``), the step messages as
        ``(channel_id, data)`` in file order, and the ``safelane`` metadata (``None`` if absent).
    """
    from mcap.records import Channel, Message, Metadata, Schema

    schemas: dict[int, Any] = {}
    channels: dict[int, tuple[Any, Any]] = {}
    step_channels: dict[int, tuple[Any, Any]] = {}
    messages: list[tuple[int, bytes]] = []
    metadata: dict[str, str] | None = None
    try:
        with open(path, "rb") as stream:
            for record in _bounded_records(path, stream):
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = (record, schemas.get(record.schema_id))
                    if record.topic == STEP_TOPIC:
                        step_channels[record.id] = channels[record.id]
                elif isinstance(record, Message):
                    if record.channel_id not in channels:
                        raise McapFormatError(f"{path}: a message refers to channel {record.channel_id}, "
                                              "which the file never defines")
                    if record.channel_id in step_channels:
                        messages.append((record.channel_id, record.data))
                elif isinstance(record, Metadata) and record.name == METADATA_NAME and metadata is None:
                    metadata = dict(record.metadata)
    except McapFormatError:
        raise
    except OSError as exc:
        raise McapFormatError(f"{path}: cannot read the file ({exc.strerror or exc})") from None
    except Exception as exc:  # noqa: BLE001 - any library failure means a corrupt file
        empty = path.is_file() and path.stat().st_size == 0
        raise McapFormatError(f"{path}: {'the file is empty' if empty else _one_line(exc)}") from None
    with open(path, "rb") as stream:
        stream.seek(max(path.stat().st_size - len(MCAP_MAGIC), 0))
        if stream.read() != MCAP_MAGIC:
            raise McapFormatError(f"{path}: data after the MCAP end magic (appended to or corrupt)")
    return step_channels, messages, metadata


def _check_step_channels(path: Path, step_channels: dict[int, Any]) -> None:
    """Refuse a file without a step channel or with a step channel of another schema or encoding."""
    if not step_channels:
        raise McapFormatError(f"{path}: no {STEP_TOPIC} channel (not a safelane rollout MCAP file)")
    for channel, schema in step_channels.values():
        name = schema.name if schema is not None else "<none>"
        encoding = schema.encoding if schema is not None else ""
        if name != STEP_SCHEMA_NAME or encoding != "jsonschema" or channel.message_encoding != "json":
            raise McapFormatError(
                f"unknown schema {name!r} (schema encoding {encoding!r}, message encoding "
                f"{channel.message_encoding!r}) on {STEP_TOPIC}: expected {STEP_SCHEMA_NAME!r} "
                "(jsonschema/json)")


def _check_metadata(path: Path, metadata: dict[str, str], n: int) -> None:
    """Refuse a ``safelane`` record of another format, or one whose step count disagrees."""
    fmt = metadata.get("format", FORMAT)
    if fmt.split("/")[0] != FORMAT.split("/")[0] or fmt.split("/")[-1].split(".")[0] != "1":
        raise McapFormatError(f"{path}: unsupported format {fmt!r} (this reader reads {FORMAT})")
    steps = metadata.get("steps")
    if steps is not None and steps != str(n):
        raise McapFormatError(f"{path}: the metadata says {steps} steps but the file holds {n} "
                              f"messages on {STEP_TOPIC}")


def _reject_constant(name: str) -> float:
    raise ValueError(f"non-standard JSON constant {name}")


def _parse_step(index: int, data: bytes) -> dict[str, Any]:
    """Parse and validate step message ``index``."""
    where = f"message {index} on {STEP_TOPIC}"
    try:
        record = json.loads(data.decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise McapFormatError(f"{where}: not valid JSON ({' '.join(str(exc).split())[:120]})") from None
    if not isinstance(record, dict):
        raise McapFormatError(f"{where}: must be a JSON object, got {type(record).__name__}")
    try:
        _check_record(record)
    except _FieldError as err:
        raise McapFormatError(f"{where}: {err}") from None
    return record


def _records_frame(records: list[dict[str, Any]]) -> pd.DataFrame:
    """The frame of validated step records, with the dtypes of :data:`COLUMNS`."""
    import pandas as pd

    data: dict[str, np.ndarray] = {}
    for name in COLUMNS:
        if name in ("collision_cause", "ego_responsible"):
            column = np.asarray([record[name] for record in records], dtype=object)
        elif _DTYPES[name] == "object":
            column = np.empty(len(records), dtype=object)
            for i, record in enumerate(records):
                column[i] = np.asarray(record[name], dtype=np.float64).astype(np.float32)
        else:
            column = np.asarray([record[name] for record in records], dtype=_DTYPES[name])
        data[name] = column
    return pd.DataFrame({name: pd.Series(data[name], dtype=_DTYPES[name]) for name in COLUMNS})


def import_mcap(path: str | Path) -> tuple[pd.DataFrame, dict[str, str]]:
    """Read a rollout back from an MCAP file written by :func:`export_mcap`.

    Only the :data:`STEP_TOPIC` channel is read (the scene channel is ignored); every step message is
    validated. Rows come back in file order.

    Args:
        path: the MCAP file.

    Returns:
        ``(frame, metadata)``: the transitions with the columns and dtypes of :data:`COLUMNS`
        (``state``, ``next_state`` and ``traffic_*`` as float32 arrays) and the ``safelane`` metadata
        record (``{}`` if the file has none).

    Raises:
        McapFormatError: the file is missing, not MCAP, truncated or corrupt, has no step channel,
            has a step channel of another schema, or holds a bad step message (the one-line message
            names the message index, the topic and the field).
    """
    path = Path(path)
    step_channels, messages, metadata = _read_file(path)
    _check_step_channels(path, step_channels)
    if metadata is not None:
        _check_metadata(path, metadata, len(messages))
    records = [_parse_step(i, data) for i, (_, data) in enumerate(messages)]
    return _records_frame(records), metadata or {}
