"""Artifacts: safetensors weights, checked before they are stored, verified whenever they are read.

A safetensors file is an 8-byte little-endian header length, a JSON header naming each tensor's
dtype, shape and byte range, then the raw bytes. :func:`inspect_safetensors` parses that header
with plain Python before anything else touches the file, so a pickle (``torch.save`` output) is
refused without ever being unpickled, and a truncated or inconsistent file never reaches a loader.

Backends store blobs by their SHA-256. :class:`LocalArtifactBackend` writes atomically
(temporary file, fsync, rename, fsync of the directory) so a crash never leaves a partial blob
under a real digest. :class:`ArtifactBackend` is the interface a second, shared backend
(S3-compatible object storage) implements so replicas on several hosts can share artifacts.
"""

from __future__ import annotations

import abc
import hashlib
import json
import logging
import math
import os
import struct
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from policy_store.errors import ArtifactIntegrityError, InvalidInputError
from policy_store.networks import NetworkSpec, expected_tensors

_log = logging.getLogger(__name__)

# dtypes accepted in weights, with their item sizes; the store keeps float weights only.
DTYPES = {"F32": 4, "F16": 2}
MAX_HEADER_BYTES = 16 * 1024 * 1024
MAX_ARTIFACT_BYTES = 1 << 30


@dataclass(frozen=True)
class TensorInfo:
    """One tensor as the safetensors header declares it."""

    dtype: str
    shape: tuple[int, ...]
    start: int
    end: int


def _looks_like_pickle(data: bytes) -> str | None:
    if data[:2] in (b"\x80\x02", b"\x80\x03", b"\x80\x04", b"\x80\x05"):
        return "a Python pickle"
    if data[:4] == b"PK\x03\x04":
        return "a zip archive (torch.save's format, which holds a pickle)"
    return None


def inspect_safetensors(data: bytes) -> dict[str, TensorInfo]:
    """Parse and check a safetensors header; an InvalidInputError says what is wrong."""
    kind = _looks_like_pickle(data)
    if kind is not None:
        raise InvalidInputError(
            f"weights are not safetensors: the file is {kind}. Pickles are never loaded; "
            "save the tensors with safetensors (e.g. safetensors.torch.save_file).",
            "weights",
        )
    if len(data) < 8:
        raise InvalidInputError("weights are not safetensors: shorter than its 8-byte header length",
                                "weights")
    (header_len,) = struct.unpack("<Q", data[:8])
    if header_len > MAX_HEADER_BYTES or header_len > len(data) - 8:
        raise InvalidInputError(
            f"weights are not safetensors or are truncated: header length {header_len} "
            f"does not fit in {len(data)} bytes",
            "weights",
        )
    try:
        header = json.loads(data[8 : 8 + header_len].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise InvalidInputError("weights are not safetensors: the header is not JSON",
                                "weights") from None
    if not isinstance(header, dict):
        raise InvalidInputError("weights are not safetensors: the header is not an object",
                                "weights")
    header.pop("__metadata__", None)
    payload = len(data) - 8 - header_len
    tensors: dict[str, TensorInfo] = {}
    for name, entry in header.items():
        tensors[name] = _tensor_info(name, entry)
    # The byte ranges must tile the payload exactly: no gaps, no overlap, nothing missing.
    cursor = 0
    for name, info in sorted(tensors.items(), key=lambda kv: kv[1].start):
        if info.start != cursor:
            raise InvalidInputError(
                f"weights: tensor {name!r} starts at byte {info.start}, expected {cursor}",
                "weights",
            )
        cursor = info.end
    if cursor != payload:
        raise InvalidInputError(
            f"weights are truncated or padded: tensors cover {cursor} bytes, "
            f"the file holds {payload}",
            "weights",
        )
    return tensors


def _tensor_info(name: str, entry: object) -> TensorInfo:
    if not isinstance(entry, dict) or set(entry) != {"dtype", "shape", "data_offsets"}:
        raise InvalidInputError(f"weights: header entry {name!r} is malformed", "weights")
    dtype, shape, offsets = entry["dtype"], entry["shape"], entry["data_offsets"]
    if dtype not in DTYPES:
        raise InvalidInputError(
            f"weights: tensor {name!r} has dtype {dtype!r}; accepted: {', '.join(DTYPES)}",
            "weights",
        )
    if not (isinstance(shape, list) and all(isinstance(d, int) and d >= 0 for d in shape)):
        raise InvalidInputError(f"weights: tensor {name!r} has a malformed shape", "weights")
    if not (isinstance(offsets, list) and len(offsets) == 2
            and all(isinstance(o, int) and o >= 0 for o in offsets)):
        raise InvalidInputError(f"weights: tensor {name!r} has malformed offsets", "weights")
    start, end = offsets
    if end - start != math.prod(shape) * DTYPES[dtype]:
        raise InvalidInputError(
            f"weights: tensor {name!r} declares {end - start} bytes for shape {shape} {dtype}",
            "weights",
        )
    return TensorInfo(dtype, tuple(shape), start, end)


def check_tensors_match_spec(tensors: dict[str, TensorInfo], spec: NetworkSpec) -> None:
    """Refuse weights whose tensor names or shapes differ from what the spec builds."""
    expected = expected_tensors(spec)
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing {missing}")
        if unexpected:
            parts.append(f"unexpected {unexpected}")
        raise InvalidInputError("weights do not match the spec: " + "; ".join(parts), "weights")
    for name, shape in expected.items():
        if tensors[name].shape != shape:
            raise InvalidInputError(
                f"weights do not match the spec: {name} has shape {list(tensors[name].shape)}, "
                f"the spec needs {list(shape)}",
                "weights",
            )


def read_tensors(data: bytes) -> dict[str, np.ndarray]:
    """The tensors of an already inspected safetensors file, as float32 numpy arrays."""
    from safetensors.numpy import load

    # Owned, writable copies: nothing keeps the file's bytes alive, and torch can take them as is.
    return {k: np.array(v, dtype=np.float32, order="C", copy=True) for k, v in load(data).items()}


def check_finite(arrays: dict[str, np.ndarray]) -> None:
    """Refuse weights holding NaN or infinity: they would poison every blended distribution."""
    for name, arr in arrays.items():
        if not np.isfinite(arr).all():
            raise InvalidInputError(f"weights: tensor {name!r} holds NaN or infinity", "weights")


def sha256(data: bytes) -> str:
    """Hex SHA-256 of ``data``."""
    return hashlib.sha256(data).hexdigest()


class ArtifactBackend(abc.ABC):
    """Content-addressed blob storage; every blob is named by the SHA-256 of its bytes."""

    @abc.abstractmethod
    def put(self, data: bytes) -> str:
        """Store ``data`` (idempotent) and return its digest, once it is durable."""

    @abc.abstractmethod
    def get(self, digest: str) -> bytes:
        """The bytes stored under ``digest``, verified; ArtifactIntegrityError otherwise."""

    @abc.abstractmethod
    def exists(self, digest: str) -> bool:
        """Whether a blob is stored under ``digest`` (not whether it verifies)."""

    @abc.abstractmethod
    def digests(self) -> Iterator[str]:
        """Every digest stored, for verification and garbage collection."""

    @abc.abstractmethod
    def describe(self) -> str:
        """Where the blobs live, for messages."""


def _check_digest(digest: str) -> None:
    if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
        raise InvalidInputError(f"invalid SHA-256 digest {digest!r}", "digest")


class LocalArtifactBackend(ArtifactBackend):
    """Blobs in a directory tree ``root/sha256/ab/abcdef...`` (a shared volume works too)."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)

    def _path(self, digest: str) -> Path:
        _check_digest(digest)
        return self.root / "sha256" / digest[:2] / digest

    def put(self, data: bytes) -> str:
        """Store ``data`` under its digest. A blob already there is kept only if its bytes hash
        to that digest; a damaged one (a disk fault, a same-size overwrite) is replaced, atomically,
        so registering the original weights again repairs it."""
        digest = sha256(data)
        path = self._path(digest)
        if path.is_file():
            try:
                if sha256(path.read_bytes()) == digest:
                    return digest
            except OSError:  # unreadable: written anew below
                pass
            _log.warning("artifact %s at %s does not match its digest: replacing it", digest, path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
        return digest

    def get(self, digest: str) -> bytes:
        path = self._path(digest)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise ArtifactIntegrityError(f"artifact {digest} is missing from {self.root}") from None
        actual = sha256(data)
        if actual != digest:
            raise ArtifactIntegrityError(
                f"artifact {digest} is corrupt: its {len(data)} bytes hash to {actual}"
            )
        return data

    def exists(self, digest: str) -> bool:
        return self._path(digest).is_file()

    def digests(self) -> Iterator[str]:
        base = self.root / "sha256"
        if not base.is_dir():
            return
        for sub in sorted(base.iterdir()):
            if sub.is_dir():
                for f in sorted(sub.iterdir()):
                    if not f.name.startswith(".tmp-"):
                        yield f.name

    def describe(self) -> str:
        return str(self.root)


def backend_from_location(location: str | os.PathLike[str]) -> ArtifactBackend:
    """The backend for a configured location: a directory path (``file://`` allowed)."""
    text = os.fspath(location)
    if text.startswith("s3://"):
        raise InvalidInputError(
            "the S3-compatible artifact backend is specified (ArtifactBackend) but not built yet; "
            "use a directory shared by the replicas",
            "artifact_root",
        )
    return LocalArtifactBackend(text.removeprefix("file://"))


def encode_safetensors(tensors: dict[str, np.ndarray], metadata: dict[str, str] | None = None) -> bytes:
    """Serialise float arrays as a safetensors file (float32), the store's weights format."""
    from safetensors.numpy import save

    arrays = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in tensors.items()}
    return save(arrays, metadata=metadata)
