"""jaxgest.data.format: the one place the shard writer and the reader take the format's names from."""

from __future__ import annotations

import hashlib
import subprocess
import sys

from jaxgest.data import reader as data
from jaxgest.data import shards
from jaxgest.data.format import FORMAT_NAME, FORMAT_VERSION, MANIFEST, PROGRESS, SUPPORTED_VERSIONS, sha256_file


def test_format_module_imports_neither_jax_nor_numpy():
    code = "import sys, jaxgest.data.format; print(sorted(m for m in ('jax', 'numpy', 'flax') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_writer_imports_neither_jax_nor_the_converters():
    code = (
        "import sys, jaxgest.data.shards, jaxgest.data.splits, jaxgest.data.synthetic; "
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'jax', 'flax', 'data_prep', 'tqdm'}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"  # dependencies run one way: data_prep -> jaxgest, never back


def test_writer_and_reader_agree(tmp_path):
    assert FORMAT_VERSION in SUPPORTED_VERSIONS and data.FORMAT_NAME == FORMAT_NAME
    assert (shards.FORMAT_NAME, shards.MANIFEST, shards.PROGRESS) == (FORMAT_NAME, MANIFEST, PROGRESS)
    assert shards.FORMAT_VERSION == FORMAT_VERSION
    blob = bytes(range(256)) * 5000  # > one 1 MiB read block
    (tmp_path / "f").write_bytes(blob)
    assert sha256_file(tmp_path / "f", chunk=4096) == sha256_file(tmp_path / "f") == hashlib.sha256(blob).hexdigest()
    assert shards.sha256_file(tmp_path / "f") == sha256_file(tmp_path / "f")
