"""Encoding on the wire: JSON or MessagePack, named by the Zenoh sample's encoding.

Publishers set the encoding (``application/json`` or ``application/msgpack``); decoders honour
it. A payload that does not decode, does not fit its Struct, or is larger than a vessel's
message can be, raises ``DecodeError`` with a counted reason; values are then checked at the
edge by the services (ranges, NaN, order).
"""

import math

import msgspec

from schemas.messages import GnssFix, PropulsionCommand

JSON = "application/json"
MSGPACK = "application/msgpack"
ENCODINGS = (JSON, MSGPACK)

_json_encoder = msgspec.json.Encoder()
_msgpack_encoder = msgspec.msgpack.Encoder()
_decoders: dict[tuple[str, type], object] = {}  # (encoding as given, kind) -> decode
# What a vessel sends is small (a GnssFix is ~250 bytes of JSON): anything larger is refused
# before it is parsed. deploy/zenoh/router.json5's low_pass_filter drops it at the router too.
VESSEL_MESSAGE_MAX_BYTES = 4096
_MAX_BYTES = {GnssFix: VESSEL_MESSAGE_MAX_BYTES, PropulsionCommand: VESSEL_MESSAGE_MAX_BYTES}


class DecodeError(ValueError):
    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def encode(message: msgspec.Struct, encoding: str = JSON) -> bytes:
    if encoding == JSON:
        return _json_encoder.encode(message)
    if encoding == MSGPACK:
        return _msgpack_encoder.encode(message)
    raise ValueError(f"unknown encoding {encoding!r}; use {' or '.join(ENCODINGS)}")


def _decoder(encoding: str, kind: type):
    """The decoder for an encoding as Zenoh reports it (e.g. 'application/json', maybe with a
    ';schema' suffix); an empty or unknown one is refused rather than guessed. Cached by the
    string as given: a sample's encoding is parsed once, not per sample."""
    key = (encoding, kind)
    if key not in _decoders:
        base = (encoding or "").split(";", 1)[0]
        if base not in ENCODINGS:
            raise DecodeError("bad_encoding", f"encoding {encoding!r} is neither {JSON} nor {MSGPACK}")
        if len(_decoders) >= 1024:  # a sender cycling through junk suffixes must not grow it
            _decoders.clear()
        _decoders[key] = (msgspec.json if base == JSON else msgspec.msgpack).Decoder(kind).decode
    return _decoders[key]


def decode(payload: bytes, encoding: str, kind: type):
    """bytes -> Struct, or DecodeError with the counted reason."""
    limit = _MAX_BYTES.get(kind)
    if limit is not None and len(payload) > limit:
        raise DecodeError("oversized", f"{len(payload)} bytes, more than the {limit} a {kind.__name__} may have")
    try:
        return _decoder(encoding, kind)(payload)
    except msgspec.ValidationError as error:
        raise DecodeError("wrong_schema", str(error)) from None
    except msgspec.DecodeError as error:
        raise DecodeError("undecodable", str(error)) from None


def finite_fields(message: msgspec.Struct) -> bool:
    """Every float field is finite (JSON cannot carry NaN, MessagePack can)."""
    return all(not isinstance(v, float) or math.isfinite(v) for v in msgspec.structs.astuple(message))


def decode_finite(payload: bytes, encoding: str, kind: type):
    """The message, or DecodeError with the counted reason: it did not decode, or a field is NaN
    or inf (``non_finite``). Only MessagePack can carry those (JSON has no NaN and msgspec
    refuses numbers beyond float range), and the check costs as much as the decoding."""
    message = decode(payload, encoding, kind)
    if not encoding.startswith(JSON) and not finite_fields(message):
        raise DecodeError("non_finite", "a field is NaN or inf")
    return message
