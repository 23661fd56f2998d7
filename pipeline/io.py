"""Atomic file output, checksums, JSON and EXR helpers shared by every stage.

Nothing is ever written in place: data goes to a temporary file in the target's folder, is
flushed to disk, then renamed over the target, so a reader sees the old file or the new one,
never a partial one.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np

TMP_PREFIX = ".tmp-"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()  # what open() would give; mkstemp's temporaries are 0600


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path next to `path` for libraries that write by file name (EXR, np.save);
    on a clean exit fsync it and rename it to `path`, on an exception remove it and leave `path`
    untouched. The temporary name keeps the suffix for libraries that choose a format by it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=TMP_PREFIX, suffix=path.name, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, path)
    except OSError as e:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if e.filename is None:       # a failed write or fsync names no file: name the target
            e.filename = str(path)
        raise
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_write(path, mode: str = "wb"):
    """Open a temporary file next to `path`; it replaces `path` only when the block completes."""
    with atomic_path(path) as tmp:
        with open(tmp, mode) as f:
            yield f


def write_bytes_atomic(path, data: bytes) -> None:
    with atomic_write(path, "wb") as f:
        f.write(data)


def write_text_atomic(path, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def canonical_json(obj) -> str:
    """Stable JSON text (sorted keys) used for hashing and for files compared byte for byte."""
    return json.dumps(obj, sort_keys=True, indent=2, ensure_ascii=False, allow_nan=False) + "\n"


def write_json_atomic(path, obj) -> None:
    write_text_atomic(path, canonical_json(obj))


def read_json(path):
    path = Path(path)
    try:
        with open(path, "r", encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: file not found") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def save_npy_atomic(path, array: np.ndarray) -> None:
    """np.save through a temporary file (np.load(mmap_mode='r') can map the result)."""
    with atomic_write(path, "wb") as f:
        np.save(f, np.ascontiguousarray(array), allow_pickle=False)


def write_exr(path, rgb, half: bool = True, attributes: dict | None = None) -> None:
    """Write an [H,W,3] linear RGB image as a zip-compressed EXR (half or float), atomically.
    Row 0 of the array is the first scanline of the file."""
    import OpenEXR

    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"{path}: expected an [H,W,3] image, got shape {rgb.shape}")
    dt = np.float16 if half else np.float32
    channels = {c: np.ascontiguousarray(rgb[..., k].astype(dt)) for k, c in enumerate("RGB")}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    if attributes:
        header.update(attributes)
    with atomic_path(path) as tmp:
        with OpenEXR.File(dict(header), channels) as f:
            f.write(str(tmp))


def read_exr(path) -> np.ndarray:
    """Read an RGB EXR into a float32 [H,W,3] array; names the file on any failure."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: EXR file not found")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            ch = f.channels()
            planes = [np.asarray(ch[c].pixels, dtype=np.float32) for c in "RGB"]
    except KeyError as e:
        raise ValueError(f"{path}: EXR lacks channel {e}") from None
    except Exception as e:  # OpenEXR raises plain exceptions for truncated/corrupt files
        raise ValueError(f"{path}: cannot read EXR ({e})") from None
    return np.stack(planes, axis=-1)
