"""The shard reader (docs/FORMAT.md): ``open_dataset`` validates a dataset's manifest and every shard (sha256,
ids, stream shapes) and raises ``DatasetError`` naming the file on any mismatch; ``Dataset`` is its index
(ids, labels, lengths, metadata) and ``Ragged`` the in-memory form of a stream (numpy only).
"""

from __future__ import annotations

import dataclasses
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from jaxgest.data.format import FORMAT_NAME, MANIFEST, PROGRESS, SUPPORTED_VERSIONS, sha256_file
from jaxgest.errors import UserError

Batch = dict[str, np.ndarray]


class DatasetError(UserError):
    """A dataset directory, manifest or shard that is missing, corrupt or inconsistent."""


@dataclasses.dataclass(frozen=True)
class Ragged:
    """Variable-length sequences stored flat: sample i is ``values[offsets[i]:offsets[i+1]]``."""

    values: np.ndarray  # (sum T, F)
    offsets: np.ndarray  # (N + 1,) int64

    def __len__(self) -> int:
        return len(self.offsets) - 1

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    def __getitem__(self, i: int) -> np.ndarray:
        return self.values[self.offsets[i] : self.offsets[i + 1]]


@dataclasses.dataclass(frozen=True)
class Dataset:
    """An opened dataset: its manifest and per-sample index (ids, labels, lengths, metadata)."""

    path: Path
    manifest: dict[str, Any]
    ids: np.ndarray
    labels: np.ndarray
    lengths: np.ndarray
    meta: dict[str, np.ndarray]
    shard_of: np.ndarray  # (N,) which shard holds sample i
    row_of: np.ndarray  # (N,) its row inside that shard

    @property
    def classes(self) -> list[str]:
        return list(self.manifest["classes"])

    @property
    def splits(self) -> dict[str, list[str]]:
        return self.manifest["splits"]

    @property
    def streams(self) -> dict[str, dict[str, Any]]:
        return self.manifest["streams"]

    def split_indices(self, split: str) -> np.ndarray:
        """Sample indices of a split, in manifest order."""
        if split not in self.splits:
            raise DatasetError(f"{self.path / 'manifest.json'}: no split {split!r}; available: {sorted(self.splits)}")
        index = {sid: i for i, sid in enumerate(self.ids)}
        missing = [s for s in self.splits[split] if s not in index]
        if missing:
            raise DatasetError(f"{self.path / 'manifest.json'}: split {split!r} names unknown samples {missing[:5]}")
        if not self.splits[split]:
            raise DatasetError(
                f"{self.path / 'manifest.json'}: split {split!r} is empty: nothing to train or evaluate "
                f"on; name another split (available: {sorted(self.splits)})"
            )
        return np.asarray([index[s] for s in self.splits[split]], dtype=np.int64)


def _load_npz(path: Path) -> np.lib.npyio.NpzFile:
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise DatasetError(f"{path}: unreadable shard: {e}") from e


def _read(z: np.lib.npyio.NpzFile, key: str, path: Path) -> np.ndarray:
    """One array of a shard; a damaged member is a DatasetError naming the shard."""
    try:
        return z[key]
    except KeyError as e:
        raise DatasetError(f"{path}: missing array {key!r}") from e
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise DatasetError(f"{path}: corrupt array {key!r}: {e}") from e


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_str_list(v: Any) -> bool:
    return isinstance(v, list) and all(isinstance(x, str) for x in v)


def _check_manifest(m: Any, mpath: Path) -> None:
    """The manifest's schema (docs/FORMAT.md): every key the reader uses, with its type; the error names the key."""

    def need(ok: bool, key: str, what: str) -> None:
        if not ok:
            raise DatasetError(f"{mpath}: {key} must be {what}")

    need(isinstance(m, dict), "the manifest", "a JSON object")
    if m.get("format") != FORMAT_NAME or m.get("version") not in SUPPORTED_VERSIONS:
        raise DatasetError(
            f"{mpath}: format {m.get('format')!r} version {m.get('version')!r}, "
            f"expected {FORMAT_NAME!r} version in {SUPPORTED_VERSIONS}"
        )
    for key in ("classes", "splits", "streams", "shards"):
        if key not in m:
            raise DatasetError(f"{mpath}: manifest lacks {key!r}")
    need(_is_str_list(m["classes"]) and len(m["classes"]) > 0, "'classes'", "a non-empty list of names")
    dup = (
        sorted({c for c in m["classes"] if m["classes"].count(c) > 1})
        if len(set(m["classes"])) != len(m["classes"])
        else []
    )
    need(not dup, "'classes'", f"distinct names (per-class results would overwrite one another), got {dup[:3]} twice")
    need(isinstance(m["splits"], dict), "'splits'", "an object {split: [sample ids]}")
    for name, members in m["splits"].items():
        need(_is_str_list(members), f"'splits.{name}'", "a list of sample ids")
        if len(set(members)) != len(members):
            raise DatasetError(f"{mpath}: 'splits.{name}' lists a sample more than once")
    need(isinstance(m["streams"], dict) and len(m["streams"]) > 0, "'streams'", "a non-empty object {name: spec}")
    for name, spec in m["streams"].items():
        shape = spec.get("shape") if isinstance(spec, dict) else None
        need(
            isinstance(shape, list)
            and len(shape) >= 1
            and shape[0] is None
            and all(_is_int(d) and d >= 1 for d in shape[1:]),
            f"'streams.{name}.shape'",
            "a list [null, sizes >= 1 ...]",
        )
        need(isinstance(spec.get("dtype"), str), f"'streams.{name}.dtype'", "a dtype name")
    need(isinstance(m["shards"], list), "'shards'", "a list")
    for k, shard in enumerate(m["shards"]):
        need(isinstance(shard, dict), f"'shards[{k}]'", "an object")
        need(
            isinstance(shard.get("file"), str) and shard["file"] != "" and "\0" not in shard["file"],
            f"'shards[{k}].file'",
            "a file name (no NUL byte)",
        )
        need(isinstance(shard.get("sha256"), str), f"'shards[{k}].sha256'", "a hex digest")
        need(_is_int(shard.get("samples")) and shard["samples"] >= 0, f"'shards[{k}].samples'", "an integer >= 0")
    need(isinstance(m.get("info", {}), dict), "'info'", "an object")
    if "frames" in m.get("info", {}):  # the training CLI's default T: a wrong one must not fall back silently
        hint, count = m["info"]["frames"], (lambda v: _is_int(v) and v >= 1)
        need(
            count(hint) or (isinstance(hint, list) and len(hint) == 2 and all(map(count, hint)) and hint[0] <= hint[1]),
            "'info.frames'",
            f"a frame count >= 1 or [shortest, longest], got {hint!r}",
        )
    need(isinstance(m.get("rejected", []), list), "'rejected'", "a list")


def read_manifest(path: str | Path) -> dict[str, Any]:
    """A dataset directory's manifest, checked against its schema (the shards are not opened)."""
    path = Path(path)
    mpath = path / MANIFEST
    if not mpath.exists():
        hint = " (an unfinished conversion: re-run the converter)" if (path / PROGRESS).exists() else ""
        raise DatasetError(f"{mpath}: no manifest{hint}")
    try:
        manifest = json.loads(mpath.read_text())
    except (OSError, UnicodeDecodeError, RecursionError, json.JSONDecodeError) as e:
        raise DatasetError(f"{mpath}: unreadable manifest: {e}") from e
    _check_manifest(manifest, mpath)
    return manifest


def _shard_path(path: Path, file: str, mpath: Path) -> Path:
    """A shard named by the manifest: a regular file inside the dataset directory (never ``/abs`` or ``../..``)."""
    spath = path / file
    root = path.resolve()
    real = spath.resolve()
    if Path(file).is_absolute() or ".." in Path(file).parts or root not in real.parents:
        raise DatasetError(f"{mpath}: shard file {file!r} is outside the dataset directory {path}")
    if not spath.exists():
        raise DatasetError(f"{spath}: shard listed in the manifest is missing")
    if not real.is_file():
        raise DatasetError(f"{spath}: shard listed in the manifest is not a regular file")
    return spath


def _check_index(spath: Path, sid: np.ndarray, lab: np.ndarray, off: np.ndarray) -> None:
    """A shard's ids, labels and offsets: strings, integers, offsets from 0 and never decreasing."""
    if sid.dtype.kind != "U" or sid.ndim != 1:
        raise DatasetError(f"{spath}: 'ids' must be (n,) strings, got {sid.dtype} {sid.shape}")
    if lab.dtype.kind not in "iu" or lab.shape != sid.shape:
        raise DatasetError(f"{spath}: 'labels' must be (n,) integers, got {lab.dtype} {lab.shape}")
    if off.dtype.kind not in "iu" or off.ndim != 1 or len(off) == 0 or off[0] != 0 or (np.diff(off) < 0).any():
        raise DatasetError(f"{spath}: 'offsets' must be integers from 0, never decreasing, got {off[:8].tolist()}...")


def open_dataset(path: str | Path, *, verify: bool = True) -> Dataset:
    """Open a dataset directory; with ``verify`` check each shard's sha256 against the manifest."""
    path = Path(path)
    mpath = path / MANIFEST
    manifest = read_manifest(path)
    ids, labels, lengths, shard_of, row_of = [], [], [], [], []
    meta: dict[str, list[np.ndarray]] = {}
    for k, shard in enumerate(manifest["shards"]):
        spath = _shard_path(path, shard["file"], mpath)
        if verify and sha256_file(spath) != shard["sha256"]:
            raise DatasetError(f"{spath}: sha256 does not match the manifest (corrupt or replaced shard)")
        with _load_npz(spath) as z:
            try:
                sid, lab, off = (_read(z, k, spath) for k in ("ids", "labels", "offsets"))
                _check_index(spath, sid, lab, off)
                for name, spec in manifest["streams"].items():
                    # shape check without loading the data: the .npy header is enough
                    shape, dtype = _npz_header(z, f"stream/{name}")
                    if dtype.kind not in "fiub" or dtype.name != spec["dtype"]:
                        raise DatasetError(
                            f"{spath}: stream {name!r} holds {dtype} values, the manifest says "
                            f"{spec['dtype']} (numbers)"
                        )
                    if list(shape[1:]) != list(spec["shape"][1:]) or shape[0] != off[-1]:
                        raise DatasetError(
                            f"{spath}: stream {name!r} has shape {shape}, "
                            f"manifest says (T={off[-1]}, *{spec['shape'][1:]})"
                        )
                fields = [f for f in z.files if f.startswith("meta/")]
                for f in fields:
                    meta.setdefault(f[5:], []).append(_read(z, f, spath))
            except KeyError as e:
                raise DatasetError(f"{spath}: missing array {e}") from e
        if len(sid) != shard["samples"] or len(off) != len(sid) + 1:
            raise DatasetError(f"{spath}: holds {len(sid)} samples, manifest says {shard['samples']}")
        ids.append(sid)
        labels.append(lab)
        lengths.append(np.diff(off))
        shard_of.append(np.full(len(sid), k, np.int64))
        row_of.append(np.arange(len(sid), dtype=np.int64))
    cat = lambda xs, dt: np.concatenate(xs) if xs else np.zeros((0,), dt)
    n = sum(len(s) for s in ids)
    meta_cat = {k: np.concatenate(v) for k, v in meta.items() if sum(len(a) for a in v) == n}
    ds = Dataset(
        path=path,
        manifest=manifest,
        ids=cat(ids, str),
        labels=cat(labels, np.int64),
        lengths=cat(lengths, np.int64),
        meta=meta_cat,
        shard_of=cat(shard_of, np.int64),
        row_of=cat(row_of, np.int64),
    )
    if len(set(ds.ids.tolist())) != len(ds.ids):
        raise DatasetError(f"{mpath}: duplicate sample ids across shards")
    bad = (ds.labels < 0) | (ds.labels >= len(manifest["classes"]))
    if bad.any():
        raise DatasetError(
            f"{mpath}: sample {str(ds.ids[bad][0])!r} has label outside the {len(manifest['classes'])} classes"
        )
    return ds


def _npz_header(z: np.lib.npyio.NpzFile, key: str) -> tuple[tuple[int, ...], np.dtype]:
    with z.zip.open(key + ".npy") as f:
        major, _ = np.lib.format.read_magic(f)
        read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
        shape, _, dtype = read(f)
    return tuple(shape), dtype
