"""msgpack encoding of rws messages, shared by recordings (MCAP) and the wire.

Every message is a msgpack map with ``schema`` (a name such as ``rws.frame``)
and ``version`` (an int). numpy arrays travel as maps that carry their dtype
and shape: ``{"dtype": "uint16", "shape": [240, 320], "data": <bytes>}``, as
those bytes compressed by zstd (``{"codec": "zstd", ...}``: lossless, for depth
images and instance masks), or as a lossless PNG / lossy JPEG image
(``{"codec": "png", "data": <bytes>}``).

Everything read here may come from a hostile or broken sender, so decoding is
bounded before anything is allocated: a raw array's declared shape times its
itemsize must equal the bytes it carries, a zstd array's frame must declare
exactly that many bytes (at most :data:`MAX_ZSTD_BYTES`) and hold nothing
else, and a PNG / JPEG image's width,
height, channels and bit depth are read from its header (PNG IHDR, JPEG SOF)
and checked against the declared shape and dtype, and against
:data:`MAX_IMAGE_PIXELS`, before ``cv2.imdecode`` runs. Each
:class:`MessageError` carries a ``reason`` from the fixed set
:data:`REASONS`, which is what services count rejects by.
"""
from __future__ import annotations

import math
from typing import Any

import cv2
import msgpack
import numpy as np
import zstandard

SCHEMA_VERSION = 1

# dtypes accepted from outside; anything else is rejected rather than guessed.
_ALLOWED_DTYPES = {"uint8", "uint16", "int8", "int16", "int32", "int64", "float32", "float64", "bool"}

# Largest image a PNG / JPEG field may declare, in pixels per frame (width x
# height; 4096 x 4096 = 16.8 Mpx, twice a 4K UHD frame). Checked on the image
# header before decoding, so a small image claiming to be huge (a
# "decompression bomb") is rejected without allocating its pixels: a decoded
# image then takes at most 4096 * 4096 * 4 channels * 2 bytes = 128 MiB.
MAX_IMAGE_PIXELS = 4096 * 4096
# zstd level of packed arrays: level 1 packs a 320x240 tabletop depth image (150 kB) into 73 kB in 0.75 ms and
# unpacks it in 0.3 ms, where PNG took 3.2 ms and 1.3 ms for 54 kB (benches/bench_codec.py; README, "Depth on
# the wire")
ZSTD_LEVEL = 1
# Largest array a zstd field may declare, in bytes: as much as the largest image a PNG may decode to (see
# above), so that a few bytes declaring gigabytes are rejected before anything is allocated.
MAX_ZSTD_BYTES = MAX_IMAGE_PIXELS * 4 * 2
# Frame indices lie in [0, MAX_INDEX): 2^31 frames is 2.27 years of a 30 fps
# camera (2^31 / 30 / 86400 / 365), so no real video reaches it, and every
# index fits an int32 and an int64 difference without overflow.
MAX_INDEX = 2 ** 31
# Limits of a raw array's declared shape (every shape rws sends has at most 3
# dimensions; numpy itself refuses more than 64 or a dimension of 2^63).
MAX_NDIM = 32
MAX_DIMENSION = 2 ** 31 - 1

# Why a message was rejected: the fixed set of categories services count
# rejects by (common.streams.StreamCounters). The error text itself may quote
# sender-chosen values, so it is never used as a counter key.
MALFORMED_MSGPACK = "malformed msgpack"
WRONG_SCHEMA = "wrong schema"
WRONG_VERSION = "wrong version"
BAD_FIELD = "bad field"                 # missing, or of the wrong type
BAD_ARRAY = "bad array"                 # dtype, shape or byte length of a packed array
BAD_IMAGE = "bad image"                 # PNG / JPEG header disagrees with the declared shape, too large, undecodable
NON_FINITE = "non-finite values"        # NaN or infinity where finite values are required
OUT_OF_RANGE = "out of range"           # an index, count, box or value outside its allowed range
INCONSISTENT = "inconsistent fields"    # fields that disagree with each other (lengths, mask vs box)
REASONS = (MALFORMED_MSGPACK, WRONG_SCHEMA, WRONG_VERSION, BAD_FIELD, BAD_ARRAY, BAD_IMAGE, NON_FINITE,
           OUT_OF_RANGE, INCONSISTENT)


class MessageError(ValueError):
    """A payload that cannot be decoded into what its schema promises.

    ``reason`` is one of :data:`REASONS` (the category it is counted under);
    the message text names the field and may quote the offending value.
    """

    def __init__(self, message: str, reason: str = BAD_FIELD) -> None:
        super().__init__(message)
        self.reason = reason if reason in REASONS else BAD_FIELD


def _short(value: Any, limit: int = 60) -> str:
    """repr of a sender-chosen value, cut so an error message stays small."""
    if isinstance(value, (str, bytes, bytearray, list, tuple)):
        value = value[:limit]            # not the repr of a megabyte string, only to cut it
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def pack_array(array: np.ndarray, codec: str = "raw", jpeg_quality: int = 95) -> dict:
    """Encode an array; ``codec`` is ``raw``, ``zstd``, ``png`` (both lossless) or ``jpeg``."""
    array = np.asarray(array)
    if codec == "raw":
        return {"dtype": array.dtype.name, "shape": list(array.shape),
                "data": np.ascontiguousarray(array).tobytes()}
    if codec == "zstd":   # the frame records its content size, which unpack_array checks before decompressing
        data = zstandard.ZstdCompressor(level=ZSTD_LEVEL).compress(np.ascontiguousarray(array).tobytes())
        return {"codec": codec, "dtype": array.dtype.name, "shape": list(array.shape), "data": data}
    image = array
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    if codec == "png":
        ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    elif codec == "jpeg":
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    else:
        raise ValueError(f"unknown array codec {codec!r}; use raw, zstd, png or jpeg")
    if not ok:
        raise ValueError(f"OpenCV could not encode a {array.dtype} array of shape {array.shape} as {codec}")
    return {"codec": codec, "dtype": array.dtype.name, "shape": list(array.shape), "data": buf.tobytes()}


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# PNG colour type -> (channels after unpack_array's RGB conversion, allowed bit
# depths). OpenCV decodes grey (0) to (H, W); RGB (2), palette (3), grey+alpha
# (4) and RGBA (6) to 3 or 4 channels, which BGR2RGB turns into (H, W, 3).
# 16-bit images decode to uint16, 1/2/4/8-bit ones to uint8.
_PNG_COLOUR_TYPES = {0: (1, (1, 2, 4, 8, 16)), 2: (3, (8, 16)), 3: (3, (1, 2, 4, 8)), 4: (3, (8, 16)),
                     6: (3, (8, 16))}
# JPEG start-of-frame markers C0-CF, except C4 (DHT), C8 (JPG) and CC (DAC)
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
# markers scanned for the frame header before giving up (real files have a handful)
_JPEG_MAX_MARKERS = 10_000


def _png_header(data: bytes, name: str) -> tuple[int, int, int, str]:
    """(height, width, channels, dtype) a PNG decodes to, read from its IHDR chunk without decoding."""
    if (len(data) < 33 or data[:8] != _PNG_SIGNATURE or data[8:12] != b"\x00\x00\x00\x0d"
            or data[12:16] != b"IHDR"):
        raise MessageError(f"{name}: not a PNG image (no PNG signature and IHDR header)", BAD_IMAGE)
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    depth, colour = data[24], data[25]
    if colour not in _PNG_COLOUR_TYPES or depth not in _PNG_COLOUR_TYPES[colour][1]:
        raise MessageError(f"{name}: PNG colour type {colour} with bit depth {depth} is not valid", BAD_IMAGE)
    return height, width, _PNG_COLOUR_TYPES[colour][0], "uint16" if depth == 16 else "uint8"


def _jpeg_header(data: bytes, name: str) -> tuple[int, int, int, str | None]:
    """(height, width, channels, dtype) a JPEG decodes to, read from its SOF segment without decoding.

    dtype is None for a precision other than 8 bits (left to the check after decoding).
    """
    if len(data) < 4 or data[0] != 0xFF or data[1] != 0xD8:
        raise MessageError(f"{name}: not a JPEG image (no start-of-image marker)", BAD_IMAGE)
    i = 2
    for _ in range(_JPEG_MAX_MARKERS):
        if i + 4 > len(data) or data[i] != 0xFF:
            break
        marker = data[i + 1]
        if marker == 0xFF:                              # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:    # markers without a length
            i += 2
            continue
        if marker in (0xD8, 0xD9, 0xDA):                # image start or end, or a scan, before any frame header
            break
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if marker in _JPEG_SOF:
            if length < 8 or i + 10 > len(data):
                break
            precision, components = data[i + 4], data[i + 9]
            height, width = int.from_bytes(data[i + 5:i + 7], "big"), int.from_bytes(data[i + 7:i + 9], "big")
            if components not in (1, 3, 4):
                raise MessageError(f"{name}: JPEG with {components} colour components is not supported", BAD_IMAGE)
            # OpenCV decodes 1 component to (H, W); 3 (YCbCr) and 4 (CMYK) to (H, W, 3)
            return height, width, 1 if components == 1 else 3, "uint8" if precision == 8 else None
        if length < 2:
            break
        i += 2 + length
    raise MessageError(f"{name}: JPEG without a readable frame header (SOF)", BAD_IMAGE)


def unpack_array(obj: Any, name: str = "array", expect_ndim: int | None = None,
                 expect_dtype: str | None = None) -> np.ndarray:
    """Decode what :func:`pack_array` made, checking it; raises MessageError naming ``name``.

    Nothing is allocated before the declared shape is known to fit: a raw
    array's bytes must be exactly shape x itemsize (the result is a view of
    them), a zstd frame must declare that many bytes, and an image's header
    must agree with the declared shape and dtype and stay within
    :data:`MAX_IMAGE_PIXELS` before it is decoded.
    """
    if not isinstance(obj, dict) or "data" not in obj or "dtype" not in obj or "shape" not in obj:
        raise MessageError(f"{name}: expected a map with dtype, shape and data", BAD_ARRAY)
    dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(dtype, str) or dtype not in _ALLOWED_DTYPES:
        raise MessageError(f"{name}: unsupported dtype {_short(dtype)}", BAD_ARRAY)
    if (not isinstance(shape, (list, tuple)) or len(shape) > MAX_NDIM
            or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s <= MAX_DIMENSION for s in shape)):
        raise MessageError(f"{name}: shape must be a list of at most {MAX_NDIM} ints in [0, {MAX_DIMENSION}], "
                           f"got {_short(shape)}", BAD_ARRAY)
    if not isinstance(data, (bytes, bytearray)):
        raise MessageError(f"{name}: data must be bytes", BAD_ARRAY)
    if expect_ndim is not None and len(shape) != expect_ndim:
        raise MessageError(f"{name}: expected {expect_ndim} dimensions, got shape {tuple(shape)}", BAD_ARRAY)
    if expect_dtype is not None and dtype != expect_dtype:
        raise MessageError(f"{name}: expected dtype {expect_dtype}, got {dtype}", BAD_ARRAY)
    codec = obj.get("codec", "raw")
    if codec == "raw":
        expected = math.prod(shape) * np.dtype(dtype).itemsize
        if len(data) != expected:
            raise MessageError(f"{name}: {len(data)} bytes do not fill shape {shape} of {dtype} ({expected} bytes)",
                               BAD_ARRAY)
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if codec == "zstd":
        return _unzstd(data, dtype, shape, name)
    if codec not in ("png", "jpeg"):
        raise MessageError(f"{name}: unknown codec {_short(codec)}", BAD_ARRAY)
    # the header first: nothing is decoded (or allocated) for an image that is too large or not as declared
    height, width, channels, image_dtype = (_png_header if codec == "png" else _jpeg_header)(data, name)
    in_header = [height, width] if channels == 1 else [height, width, channels]
    if list(shape) != in_header or (image_dtype is not None and image_dtype != dtype):
        raise MessageError(f"{name}: the {codec} header says {image_dtype or '?'}{in_header}, "
                           f"the message says {dtype}{list(shape)}", BAD_IMAGE)
    if height == 0 or width == 0 or height * width > MAX_IMAGE_PIXELS:
        raise MessageError(f"{name}: {codec} image of {width}x{height} pixels is empty or larger than "
                           f"{MAX_IMAGE_PIXELS} pixels", BAD_IMAGE)
    try:
        array = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if array is not None and array.ndim == 3:
            array = cv2.cvtColor(array, cv2.COLOR_BGR2RGB)
    except cv2.error:
        array = None
    if array is None:
        raise MessageError(f"{name}: the {codec} image does not decode", BAD_IMAGE)
    if list(array.shape) != list(shape) or array.dtype.name != dtype:
        raise MessageError(f"{name}: decoded {array.dtype}{list(array.shape)}, header says {dtype}{shape}", BAD_IMAGE)
    return array


def encode(schema: str, body: dict) -> bytes:
    """msgpack bytes of ``body`` under ``schema`` and the current version."""
    return msgpack.packb({"schema": schema, "version": SCHEMA_VERSION, **body}, use_bin_type=True)


def decode(payload: bytes, schema: str) -> dict:
    """Decode and check the envelope of a message; raises MessageError."""
    try:
        message = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several unrelated types
        raise MessageError(f"{schema}: payload is not valid msgpack ({type(exc).__name__}: {_short(str(exc), 120)})",
                           MALFORMED_MSGPACK) from None
    if not isinstance(message, dict):
        raise MessageError(f"{schema}: payload is not a msgpack map", MALFORMED_MSGPACK)
    if message.get("schema") != schema:
        raise MessageError(f"expected schema {schema!r}, got {_short(message.get('schema'))}", WRONG_SCHEMA)
    version = message.get("version")
    if type(version) is not int or version != SCHEMA_VERSION:
        raise MessageError(f"{schema}: unsupported schema version {_short(version)} "
                           f"(this build reads version {SCHEMA_VERSION})", WRONG_VERSION)
    return message


def require(message: dict, key: str, kind: type | tuple, schema: str) -> Any:
    """message[key], checked to be of ``kind``; raises MessageError naming the field."""
    if key not in message:
        raise MessageError(f"{schema}: missing field {key!r}", BAD_FIELD)
    value = message[key]
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise MessageError(f"{schema}: field {key!r} has type {type(value).__name__}", BAD_FIELD)
    return value


def require_int(message: dict, key: str, schema: str, low: int, high: int | None = None) -> int:
    """message[key] as an int in [low, high) (no upper bound when ``high`` is None); raises MessageError."""
    value = require(message, key, int, schema)
    if value < low or (high is not None and value >= high):
        allowed = f">= {low}" if high is None else f"in [{low}, {high})"
        raise MessageError(f"{schema}: field {key!r} is {value}, must be {allowed}", OUT_OF_RANGE)
    return value


def require_index(message: dict, key: str, schema: str) -> int:
    """A frame index: an int in [0, MAX_INDEX)."""
    return require_int(message, key, schema, 0, MAX_INDEX)


def require_count(message: dict, key: str, schema: str) -> int:
    """A count: an int >= 0."""
    return require_int(message, key, schema, 0)


def _unzstd(data: bytes, dtype: str, shape: list[int], name: str) -> np.ndarray:
    """The array a zstd field holds: its one frame must declare exactly shape x itemsize bytes, at most
    :data:`MAX_ZSTD_BYTES`, before it is decompressed (into no more than that), and nothing may follow it."""
    expected = math.prod(shape) * np.dtype(dtype).itemsize
    if expected > MAX_ZSTD_BYTES:
        raise MessageError(f"{name}: shape {shape} of {dtype} is {expected} bytes, more than the "
                           f"{MAX_ZSTD_BYTES} a zstd array may hold", BAD_ARRAY)
    try:
        declared = zstandard.frame_content_size(data)
    except zstandard.ZstdError:
        raise MessageError(f"{name}: not a zstd frame", BAD_ARRAY) from None
    if declared != expected:
        said = "no size" if declared < 0 else f"{declared} bytes"
        raise MessageError(f"{name}: the zstd frame declares {said}, shape {shape} of {dtype} needs {expected}",
                           BAD_ARRAY)
    try:
        raw = zstandard.ZstdDecompressor().decompress(data, max_output_size=expected, allow_extra_data=False)
    except zstandard.ZstdError as exc:
        raise MessageError(f"{name}: the zstd frame does not decompress ({_short(str(exc))})", BAD_ARRAY) from None
    if len(raw) != expected:
        raise MessageError(f"{name}: the zstd frame held {len(raw)} bytes, not {expected}", BAD_ARRAY)
    return np.frombuffer(raw, dtype=dtype).reshape(shape)
