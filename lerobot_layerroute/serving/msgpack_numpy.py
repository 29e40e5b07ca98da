"""msgpack with NumPy arrays, in the wire format of openpi's ``openpi_client.msgpack_numpy``.

An array travels as the map ``{"__ndarray__": True, "data": <raw bytes>, "dtype": <dtype.str>,
"shape": [...]}`` and a NumPy scalar as ``{"__npgeneric__": True, "data": <item>, "dtype":
<dtype.str>}`` (keys are msgpack binary strings); everything else is plain msgpack. Decoding
also accepts the ``{"nd": True, "type": ..., "kind": ..., "shape": ..., "data": ...}`` maps of
the ``msgpack-numpy`` package, so clients of either convention can talk to the server.

Decoding treats every frame as hostile (:class:`DecodeLimits`): only plain boolean, integer
and floating dtypes of at most 8 bytes are built (object, void, structured, complex,
string and datetime dtypes are refused: an object array built over client bytes would read
them as Python object pointers), a declared shape must match the bytes that came exactly,
and nesting depth, array rank, element counts and string/container sizes are bounded. Any
violation raises :class:`FrameDecodeError`, which names it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

#: Dtype kinds an array or scalar may have on the wire: bool, signed, unsigned, float.
ALLOWED_KINDS = frozenset("biuf")
#: The widest item accepted (float64 / int64).
MAX_ITEMSIZE = 8


class FrameDecodeError(ValueError):
    """A frame that is not safe, valid msgpack-numpy; the message says what is wrong."""


@dataclass(frozen=True)
class DecodeLimits:
    """Bounds on what one frame may hold."""

    #: Nesting of maps and lists (an observation needs 3 or 4).
    max_depth: int = 16
    #: Dimensions of one array.
    max_ndim: int = 8
    #: Elements of one array (2**26: a 4096 x 4096 x 4 image).
    max_elements: int = 2**26
    #: Entries of one msgpack map or list, and characters of one string.
    max_container_len: int = 1 << 16
    max_str_len: int = 1 << 20


DEFAULT_LIMITS = DecodeLimits()


def check_dtype(spec: Any) -> np.dtype:
    """The NumPy dtype a frame declares, if it is one this decoder builds; else :class:`FrameDecodeError`."""
    if isinstance(spec, bytes):
        try:
            spec = spec.decode("ascii")
        except UnicodeDecodeError:
            raise FrameDecodeError(f"dtype {spec[:32]!r} is not an ASCII dtype string") from None
    if not isinstance(spec, str) or not 1 <= len(spec) <= 8:
        raise FrameDecodeError(f"dtype must be a short dtype string such as '<f4', got {str(spec)[:40]!r}")
    try:
        dtype = np.dtype(spec)
    except (TypeError, ValueError, SyntaxError) as e:
        raise FrameDecodeError(f"dtype {spec!r} is not a NumPy dtype ({e})") from None
    if (
        dtype.kind not in ALLOWED_KINDS
        or dtype.fields is not None
        or dtype.subdtype is not None
        or dtype.hasobject
        or dtype.itemsize > MAX_ITEMSIZE
    ):
        raise FrameDecodeError(
            f"dtype {spec!r} ({dtype}) is refused: only bool, integer and float dtypes of at most "
            f"{MAX_ITEMSIZE} bytes are accepted"
        )
    return dtype


def _check_shape(shape: Any, limits: DecodeLimits) -> tuple[int, ...]:
    if not isinstance(shape, (list, tuple)) or len(shape) > limits.max_ndim:
        raise FrameDecodeError(
            f"shape must be a list of at most {limits.max_ndim} sizes, got {str(shape)[:60]!r}"
        )
    if not all(
        isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= limits.max_elements for d in shape
    ):
        raise FrameDecodeError(
            f"shape sizes must be integers in 0..{limits.max_elements}, got {list(shape)[:8]}"
        )
    count = 1
    for d in shape:
        count *= d
        if count > limits.max_elements:
            raise FrameDecodeError(f"shape {list(shape)} declares more than {limits.max_elements} elements")
    return tuple(shape)


def _array(data: Any, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    if not isinstance(data, bytes):
        raise FrameDecodeError(f"array data must be binary, got {type(data).__name__}")
    expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if len(data) != expected:
        raise FrameDecodeError(
            f"array of shape {list(shape)} and dtype {dtype.str} needs {expected} bytes, the frame holds {len(data)}"
        )
    if dtype.kind == "b":  # any byte other than 0 is True (NumPy leaves other bytes undefined)
        return np.frombuffer(data, dtype=np.uint8).reshape(shape) != 0
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _scalar(data: Any, dtype: np.dtype) -> np.generic:
    types = (bool,) if dtype.kind == "b" else (int,) if dtype.kind in "iu" else (int, float)
    if not isinstance(data, types) or (dtype.kind != "b" and isinstance(data, bool)):
        raise FrameDecodeError(
            f"a {dtype} scalar needs a {' or '.join(t.__name__ for t in types)}, got {data!r:.40}"
        )
    try:
        return dtype.type(data)
    except (OverflowError, ValueError) as e:
        raise FrameDecodeError(f"{data!r} is not a {dtype} value ({e})") from None


def _decoder(limits: DecodeLimits):
    def decode(obj: dict) -> Any:
        if b"__ndarray__" in obj:
            dtype = check_dtype(obj.get(b"dtype"))
            return _array(obj.get(b"data"), dtype, _check_shape(obj.get(b"shape"), limits))
        if b"__npgeneric__" in obj:
            return _scalar(obj.get(b"data"), check_dtype(obj.get(b"dtype")))
        if b"nd" in obj and b"type" in obj and b"data" in obj:  # the msgpack-numpy package's encoding
            if obj.get(b"kind") not in (b"", "", None):
                raise FrameDecodeError(f"msgpack-numpy kind {str(obj.get(b'kind'))[:20]!r} is refused")
            dtype = check_dtype(obj[b"type"])
            if obj[b"nd"]:
                return _array(obj[b"data"], dtype, _check_shape(obj.get(b"shape"), limits))
            return _array(obj[b"data"], dtype, (1,))[0]
        return obj

    return decode


def check_depth(obj: Any, max_depth: int) -> None:
    """Raise :class:`FrameDecodeError` when maps and lists nest deeper than ``max_depth``."""
    stack = [(obj, 1)]
    while stack:
        value, depth = stack.pop()
        if isinstance(value, (dict, list, tuple)):
            if depth > max_depth:
                raise FrameDecodeError(f"the frame nests deeper than {max_depth} levels")
            children = value.values() if isinstance(value, dict) else value
            stack.extend((child, depth + 1) for child in children)


def packb(obj: Any) -> bytes:
    """Serialise ``obj`` (dicts, lists, strings, numbers, NumPy arrays and scalars)."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes, limits: DecodeLimits = DEFAULT_LIMITS) -> Any:
    """Deserialise one frame from :func:`packb` (or an openpi / msgpack-numpy client), within ``limits``."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise FrameDecodeError(f"a frame must be bytes, got {type(data).__name__}")
    try:
        obj = msgpack.unpackb(
            data,
            object_hook=_decoder(limits),
            raw=False,
            strict_map_key=False,
            max_str_len=limits.max_str_len,
            max_array_len=limits.max_container_len,
            max_map_len=limits.max_container_len,
            max_ext_len=0,
        )
    except FrameDecodeError:
        raise
    except Exception as e:  # truncated, extra data, stack overflow, bad UTF-8, unhashable keys, ...
        raise FrameDecodeError(f"the frame is not valid msgpack ({type(e).__name__}: {e})") from None
    check_depth(obj, limits.max_depth)
    return obj


def _encode(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)):
        try:
            check_dtype(obj.dtype.str)  # refuse what the decoder refuses
        except FrameDecodeError as e:
            raise ValueError(f"Unsupported dtype for msgpack-numpy: {obj.dtype} ({e})") from None
    if isinstance(obj, np.ndarray):
        return {
            b"__ndarray__": True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


class Packer(msgpack.Packer):
    """A reusable packer with NumPy support (``Packer().pack(obj)``), like openpi's."""

    def __init__(self) -> None:
        super().__init__(default=_encode, use_bin_type=True)
