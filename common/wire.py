"""msgpack encoding of the pydantic messages (common.messages, common.protocol).

A message travels as a msgpack map of its fields; bytes fields (genomes) stay raw msgpack bin, so a
float32 genome is sent as is. decode() checks the protocol version before validating, and turns
every failure (bad bytes, wrong version, failed validation) into a WireError.
"""

from __future__ import annotations

from typing import Any, Protocol, TypeVar

import msgpack
from pydantic import ValidationError

from demewalk.common.messages import PROTOCOL_VERSION, Message

M = TypeVar("M", bound=Message)

#: The MIME type set on every msgpack payload (informative: decode() does not rely on it).
MSGPACK = "application/msgpack"
#: Upper bound on an accepted payload (bytes): far above a batch of jobs, small enough to refuse junk.
MAX_PAYLOAD = 64 * 1024 * 1024


class WireError(ValueError):
    """Bytes that are not a valid message of the expected model."""


class VersionError(WireError):
    """A well-formed message of another protocol version."""


class _HasToBytes(Protocol):
    def to_bytes(self) -> bytes: ...


def encode(msg: Message) -> bytes:
    """The message as msgpack bytes."""
    return msgpack.packb(msg.model_dump(mode="python"), use_bin_type=True)


def _as_bytes(data: Any) -> bytes:
    if isinstance(data, bytes | bytearray | memoryview):
        return bytes(data)
    if hasattr(data, "to_bytes"):  # zenoh.ZBytes
        return bytes(data.to_bytes())
    if data is None:
        raise WireError("no payload")
    raise WireError(f"payload of type {type(data).__name__} is not bytes")


def unpack(data: bytes | bytearray | memoryview | _HasToBytes | None) -> dict[str, Any]:
    """The msgpack map of a message whose protocol version is ours; WireError otherwise."""
    raw = _as_bytes(data)
    if len(raw) > MAX_PAYLOAD:
        raise WireError(f"payload of {len(raw)} bytes exceeds {MAX_PAYLOAD}")
    try:
        obj = msgpack.unpackb(raw, raw=False, strict_map_key=True)
    except Exception as err:  # msgpack raises several unrelated types (ExtraData, FormatError, ...)
        raise WireError(f"malformed msgpack ({type(err).__name__}: {err})") from None
    if not isinstance(obj, dict):
        raise WireError(f"expected a msgpack map, got {type(obj).__name__}")
    version = obj.get("protocol")
    if version != PROTOCOL_VERSION:
        raise VersionError(f"protocol version {version!r}, this side speaks {PROTOCOL_VERSION}")
    return obj


def decode(data: bytes | bytearray | memoryview | _HasToBytes | None, model: type[M]) -> M:
    """Decode and validate one message of the given model; WireError on any failure."""
    obj = unpack(data)
    try:
        return model.model_validate(obj)
    except ValidationError as err:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or '(top)'}: {e['msg']}" for e in err.errors()[:5]
        )
        more = f" (+{err.error_count() - 5} more)" if err.error_count() > 5 else ""
        raise WireError(f"invalid {model.__name__}: {problems}{more}") from None
