"""What the shard writer (jaxgest.data.shards) and the reader (jaxgest.data) must agree on (docs/FORMAT.md).

Standard library only, so that the JAX-free writer and the reader import the same names:
``from jaxgest.data.format import FORMAT_NAME, sha256_file`` (``import jaxgest`` does not import JAX).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

FORMAT_NAME = "jaxgest-shards"
FORMAT_VERSION = 1  # what the writer writes
SUPPORTED_VERSIONS = (1,)  # what the reader reads
MANIFEST = "manifest.json"
PROGRESS = "progress.json"  # present only while a conversion is unfinished


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes, read in ``chunk``-byte blocks (the per-shard checksum of the manifest)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()
