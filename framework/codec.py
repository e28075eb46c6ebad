"""The one codec: irmap messages to bytes and back.

Wire format (``docs/protocol.md`` is the normative text):

* the payload is a MessagePack map from field name to value;
* a numeric array is a map ``{"dtype": str, "shape": [int...], "data": bin}``
  whose ``data`` holds the raw little-endian bytes in C order;
* the schema name and version travel in Zenoh's encoding field:
  ``application/msgpack;<schema>/<version>``, e.g.
  ``application/msgpack;irmap.Scan/1``.

:func:`decode` checks all of it and raises :class:`DecodeError` and nothing
else, whatever the bytes.
"""

from __future__ import annotations

from functools import lru_cache

import msgpack
import numpy as np
import pydantic

from irmap.framework.errors import DecodeError
from irmap.framework.messages import BATCH_SCHEMA, MESSAGES, Message, _ArraySpec

MIME = "application/msgpack"
#: dtypes an array may have on the wire (all little-endian or single-byte)
WIRE_DTYPES = {"<f4", "<f8", "<i4", "<i8", "<u4", "|u1", "|i1", "<i2", "<u2"}
#: refuse absurd payloads before allocating for them
MAX_PAYLOAD = 64 * 1024 * 1024
#: the encoding of a batch: several messages of one numbered stream in one sample (docs/protocol.md, "Batches")
BATCH_ENCODING = f"{MIME};{BATCH_SCHEMA[0]}/{BATCH_SCHEMA[1]}"
#: the most messages one batch may carry
MAX_BATCH = 256


def encoding_of(cls: type[Message]) -> str:
    return f"{MIME};{cls.schema_name}/{cls.version}"


@lru_cache(maxsize=None)
def _array_fields(cls: type[Message]) -> frozenset[str]:
    names = set()
    for name, field in cls.model_fields.items():
        if any(isinstance(getattr(m, "func", None), _ArraySpec) for m in field.metadata):
            names.add(name)
    return frozenset(names)


def _pack_array(arr: np.ndarray) -> dict:
    arr = np.ascontiguousarray(arr)
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}


def encode(msg: Message) -> tuple[bytes, str]:
    """``(payload, encoding)`` for ``msg``."""
    cls = type(msg)
    arrays = _array_fields(cls)
    body = {}
    for name in cls.model_fields:
        value = getattr(msg, name)
        body[name] = _pack_array(value) if name in arrays else value
    return msgpack.packb(body, use_bin_type=True), encoding_of(cls)


def parse_encoding(encoding: str) -> type[Message]:
    """The message class an encoding string names; :class:`DecodeError` if none."""
    mime, sep, schema = str(encoding).partition(";")
    if mime != MIME or not sep:
        raise DecodeError(f"encoding {encoding!r}: expected '{MIME};<schema>/<version>'")
    name, _, version = schema.rpartition("/")
    cls = MESSAGES.get(name)
    if cls is None:
        raise DecodeError(f"encoding {encoding!r}: unknown schema {name!r}", [f"known: {', '.join(sorted(MESSAGES))}"])
    if version != str(cls.version):
        raise DecodeError(f"encoding {encoding!r}: {name} version {version!r} is not supported (this build speaks {cls.version})")
    return cls


def _unpack_array(name: str, value: object) -> np.ndarray:
    if not isinstance(value, dict) or set(value) != {"dtype", "shape", "data"}:
        raise DecodeError(f"field {name!r}: an array must be a map with keys dtype, shape, data")
    dtype, shape, data = value["dtype"], value["shape"], value["data"]
    if not isinstance(dtype, str) or dtype not in WIRE_DTYPES:
        raise DecodeError(f"field {name!r}: dtype {dtype!r} not allowed on the wire")
    if not isinstance(shape, list) or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**31 for s in shape):
        raise DecodeError(f"field {name!r}: shape must be a list of non-negative integers")
    if not isinstance(data, bytes):
        raise DecodeError(f"field {name!r}: data must be binary")
    dt = np.dtype(dtype)
    count = 1
    for s in shape:  # Python ints: no overflow, and a huge shape is refused before numpy sees it
        count *= s
    if count * dt.itemsize != len(data):
        raise DecodeError(f"field {name!r}: {len(data)} bytes for shape {shape} of {dtype}")
    return np.frombuffer(data, dtype=dt).reshape(shape)


def _unpack_map(what: str, payload: bytes) -> dict:
    """The MessagePack map of one payload (``what`` names it in the DecodeError)."""
    if len(payload) > MAX_PAYLOAD:
        raise DecodeError(f"{what}: payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise DecodeError(f"{what}: not MessagePack ({type(exc).__name__}: {exc})") from None
    if not isinstance(body, dict):
        raise DecodeError(f"{what}: payload must be a map, got {type(body).__name__}")
    return body


def decode_as(cls: type[Message], payload: bytes) -> Message:
    body = _unpack_map(cls.schema_name, payload)
    arrays = _array_fields(cls)
    fields = {}
    for key, value in body.items():
        fields[key] = _unpack_array(key, value) if key in arrays else value
    try:
        return cls.model_validate(fields)
    except pydantic.ValidationError as exc:
        problems = [f"{'.'.join(map(str, e['loc'])) or '(message)'}: {e['msg']}" for e in exc.errors()]
        raise DecodeError(f"{cls.schema_name}: invalid message", problems) from None
    except (TypeError, ValueError, OverflowError) as exc:
        raise DecodeError(f"{cls.schema_name}: invalid message ({exc})") from None


def decode(payload: bytes, encoding: str) -> Message:
    """Decode and validate one payload; raises :class:`DecodeError` only."""
    return decode_as(parse_encoding(encoding), payload)


def encode_batch(cls: type[Message], payloads: list[bytes]) -> tuple[bytes, str]:
    """``(payload, BATCH_ENCODING)`` of one batch: ``payloads`` are messages of ``cls`` as :func:`encode` made them."""
    return msgpack.packb({"schema": encoding_of(cls), "items": list(payloads)}, use_bin_type=True), BATCH_ENCODING


def decode_batch(payload: bytes) -> tuple[type[Message], list[bytes]]:
    """The message class and the items of one batch; :class:`DecodeError` if the envelope is not sound
    (each item is decoded on its own, with :func:`decode_as`, so one bad item costs only itself)."""
    body = _unpack_map(BATCH_SCHEMA[0], payload)
    if set(body) != {"schema", "items"}:
        raise DecodeError("irmap.Batch: payload must be a map with keys schema, items")
    schema, items = body["schema"], body["items"]
    if not isinstance(schema, str):
        raise DecodeError("irmap.Batch: schema must be a string such as 'application/msgpack;irmap.Scan/2'")
    cls = parse_encoding(schema)
    if not cls.replayable:
        raise DecodeError(f"irmap.Batch: {cls.schema_name} is not a numbered stream; only those travel in batches")
    if not isinstance(items, list) or not 1 <= len(items) <= MAX_BATCH or not all(isinstance(i, bytes) for i in items):
        raise DecodeError(f"irmap.Batch: items must be a list of 1 to {MAX_BATCH} binary payloads")
    return cls, items


def count_items(payload: bytes, encoding: str) -> int:
    """How many messages one sample carries without decoding them: a batch's items, else 1 (an unsound
    envelope too: it is one payload refused)."""
    if encoding != BATCH_ENCODING:
        return 1
    try:
        return len(decode_batch(payload)[1])
    except DecodeError:
        return 1


def decode_all(payload: bytes, encoding: str) -> list[Message]:
    """Every message of one sample: a batch's, in order, or the one message (:class:`DecodeError` only)."""
    if encoding == BATCH_ENCODING:
        cls, items = decode_batch(payload)
        return [decode_as(cls, item) for item in items]
    return [decode(payload, encoding)]
