"""Checksums over what a resume trusts besides the state's leaves.

* :func:`seal` / :func:`verify`: a SHA-256 of a checkpoint's whole metadata
  (config, counters, labels, keys, options, the metrics.csv length, the leaf
  CRCs), stored in the metadata itself under ``meta_sha256``. One changed
  byte anywhere (``"gamma": 0.99`` -> ``0.98``) fails it.
* :func:`prefix_crc`: CRC32 of the first ``n`` bytes of a file: the rows of
  metrics.csv a checkpoint vouches for, checked before a resume cuts the
  file back to them.
"""
from __future__ import annotations

import hashlib
import json
import zlib
from typing import Optional

FIELD = "meta_sha256"


def digest(meta: dict) -> str:
    """SHA-256 (hex) of ``meta`` without its :data:`FIELD`, as canonical JSON (sorted keys)."""
    body = {k: v for k, v in meta.items() if k != FIELD}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def seal(meta: dict) -> dict:
    """``meta`` with its digest added under :data:`FIELD`."""
    return {**meta, FIELD: digest(meta)}


def verify(meta: dict) -> Optional[str]:
    """None if ``meta`` carries a matching digest, else why not (one phrase)."""
    want = meta.get(FIELD)
    if not isinstance(want, str):
        return f"has no {FIELD}"
    if digest(meta) != want:
        return "fails its checksum (modified or corrupt)"
    return None


def prefix_crc(path: str, n: int) -> Optional[int]:
    """CRC32 of the first ``n`` bytes of ``path``; None if the file is shorter or absent."""
    try:
        with open(path, "rb") as f:
            data = f.read(n)
    except FileNotFoundError:
        return None if n else 0
    return zlib.crc32(data) if len(data) == n else None
