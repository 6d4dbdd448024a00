"""The jaxgest shard format's writer and the shared conversion driver (standard library + numpy, JAX-free).

A dataset is a directory::

    manifest.json           format, version, classes, streams, splits, rejected, shards, provenance
    shard-00000.npz         samples 0..n-1 of shard 0, ragged along time (see docs/FORMAT.md)
    shard-00000.json        the shard's sidecar: ids, metadata, rejected, sha256 (what resume reads)
    ...

Every file is written atomically (temp file in the same directory, fsync, rename). A
converter splits its sorted input list into fixed shards; shard k is finished when its
``.npz`` and sidecar exist and the sha256 matches, so re-running skips finished shards. The
manifest is written last, from the sidecars; a directory without ``manifest.json`` is an
unfinished conversion, never a dataset.

Every converter (synthetic, NTU, OpenPose, ChaLearn, arrays) goes through ``convert``; the
format's names come from ``jaxgest.data.format``, and ``jaxgest.data`` is the reading half.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import hashlib
import itertools
import json
import os
import platform
import sys
import tempfile
import threading
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from jaxgest import __version__
from jaxgest.data import splits as splits_lib
from jaxgest.data.format import FORMAT_NAME, FORMAT_VERSION, MANIFEST, PROGRESS, sha256_file
from jaxgest.errors import DatasetWarning, UserError


class ShardError(UserError):
    """A dataset directory or shard that is corrupt, mismatched or not writable."""


class RejectSample(Exception):
    """Raised by a converter's per-item function: the item is skipped and reported with this reason."""


# What a per-item function may raise for an item that is the input's fault (its reason is recorded,
# the run goes on): a converter's format error, an unreadable file, bytes that are not text, a file
# nested too deeply or claiming more memory than there is. Anything else (KeyError, IndexError, a
# plain ValueError or TypeError) is a bug and propagates.
INPUT_ERRORS = (UserError, OSError, UnicodeDecodeError, RecursionError, MemoryError)


def display_name(name: str) -> str:
    """``name`` as valid text: a file name's undecodable bytes (surrogate escapes) become ``\\xNN``."""
    try:
        name.encode("utf-8")
        return name
    except UnicodeEncodeError:
        return name.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")


def text(value: Any, what: str) -> str:
    """A name (id, class) as ``str``: bytes are decoded as UTF-8, never stored as ``"b'...'"``."""
    if isinstance(value, (bytes, np.bytes_)):
        try:
            return bytes(value).decode("utf-8")
        except UnicodeDecodeError as e:
            raise ShardError(f"{what} {bytes(value)!r} is not UTF-8 text") from e
    return str(value)


@dataclasses.dataclass
class Sample:
    """One sample: ragged streams (each (T, ...) with the same T) plus metadata."""

    id: str
    label: int
    streams: dict[str, np.ndarray]
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def length(self) -> int:
        return int(next(iter(self.streams.values())).shape[0])


@dataclasses.dataclass(frozen=True)
class StreamSpec:
    """A stream's per-frame shape (without T) and dtype."""

    shape: tuple[int, ...]
    dtype: str = "float32"

    def to_json(self) -> dict[str, Any]:
        return {"shape": [None, *self.shape], "dtype": self.dtype}

    @staticmethod
    def from_json(d: dict[str, Any]) -> StreamSpec:
        return StreamSpec(tuple(int(s) for s in d["shape"][1:]), str(d["dtype"]))


# --------------------------------------------------------------------------- atomic I/O


_UMASK = os.umask(0)
os.umask(_UMASK)


@contextlib.contextmanager
def _atomic_file(path: Path) -> Iterator[BinaryIO]:
    """A temp file beside ``path``; when the block ends without error it is fsynced and renamed onto ``path``,
    so readers see either the old file or the whole new one. On an error the temp file is removed."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp makes 0600 files; a dataset is for every user
        with os.fdopen(fd, "w+b") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see either the old file or the whole new one."""
    with _atomic_file(path) as f:
        f.write(data)


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1, sort_keys=False) + "\n").encode())


def _meta_array(values: list[Any]) -> np.ndarray:
    """Metadata column as a numpy array: ints, floats, or unicode strings."""
    if all(isinstance(v, (bool, np.bool_)) for v in values):
        return np.asarray(values, dtype=bool)
    if all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in values):
        return np.asarray(values, dtype=np.int64)
    if all(isinstance(v, (int, float, np.integer, np.floating)) for v in values):
        return np.asarray(values, dtype=np.float64)
    return np.asarray([str(v) for v in values], dtype=str)


def _shard_arrays(samples: Sequence[Sample], streams: dict[str, StreamSpec]) -> dict[str, np.ndarray]:
    """The arrays of one shard's ``.npz``: per stream the samples concatenated along T, plus offsets."""
    lengths = np.asarray([s.length for s in samples], dtype=np.int64)
    arrays: dict[str, np.ndarray] = {
        "ids": np.asarray([s.id for s in samples], dtype=str),
        "labels": np.asarray([s.label for s in samples], dtype=np.int64),
        "offsets": np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
    }
    for name, spec in streams.items():
        parts = []
        for s in samples:
            if name not in s.streams:
                raise ShardError(f"sample {s.id!r} has no stream {name!r}")
            a = np.asarray(s.streams[name])
            if a.shape[1:] != spec.shape or a.shape[0] != s.length:
                raise ShardError(
                    f"sample {s.id!r} stream {name!r} has shape {a.shape}, expected (T={s.length}, *{spec.shape})"
                )
            parts.append(a)
        out = np.empty((int(lengths.sum()), *spec.shape), spec.dtype)
        if parts:
            np.concatenate(parts, out=out, casting="unsafe")  # as astype: one copy, into the result
        arrays[f"stream/{name}"] = out
    keys = sorted({k for s in samples for k in s.meta})
    for k in keys:
        missing = [s.id for s in samples if k not in s.meta]
        if missing:
            raise ShardError(f"metadata field {k!r} missing for samples {missing[:3]}")
        arrays[f"meta/{k}"] = _meta_array([s.meta[k] for s in samples])
    return arrays


def atomic_write_npz(path: Path, arrays: dict[str, np.ndarray]) -> str:
    """``np.savez`` straight into an atomic file (no in-memory copy of the archive); returns its sha256.

    The hash is read back from the page cache: zipfile patches each member's header after
    writing it, so the bytes cannot be hashed on the way out.
    """
    with _atomic_file(path) as f:
        np.savez(f, **arrays)  # uncompressed: the reader loads it fast
        f.flush()
        f.seek(0)
        return hashlib.file_digest(f, "sha256").hexdigest()


# --------------------------------------------------------------------------- writer


def _provenance(command: Sequence[str] | None) -> dict[str, Any]:
    versions = {"python": platform.python_version(), "numpy": np.__version__, "jaxgest": __version__}
    return {
        "command": list(command if command is not None else sys.argv),
        "versions": versions,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }


def check_apart(out: str | os.PathLike, sources: dict[str, str | os.PathLike], out_flag: str = "--out") -> None:
    """A ShardError when the output directory lies inside a source (a second run would read its own output)
    or a source inside the output; ``sources``: {flag: path} (a directory, or a file such as an .npz)."""
    where = Path(out).resolve()
    for flag, src in sources.items():
        src = Path(src).resolve()
        if where == src or src in where.parents:
            raise ShardError(
                f"{out_flag} {out} lies inside {flag} {src}: a second run would read the output as "
                f"input; give an {out_flag} outside it"
            )
        if where in src.parents:
            raise ShardError(f"{flag} {src} lies inside {out_flag} {out}: give an {out_flag} apart from the input")


class DatasetWriter:
    """Writes shards and the manifest of one dataset directory, resumably.

    ``fingerprint`` identifies what is being converted (source, arguments that change the
    output, converter version). Re-opening a directory written with another fingerprint is
    an error, so a resumed run never mixes two conversions.
    """

    def __init__(
        self,
        out_dir: str | os.PathLike,
        *,
        name: str,
        classes: Sequence[str],
        streams: dict[str, StreamSpec],
        fingerprint: dict[str, Any],
        command: Sequence[str] | None = None,
        sources: dict[str, str | os.PathLike] | None = None,
    ):
        self.out = Path(out_dir)
        check_apart(self.out, sources or {})
        self.name = name
        self.classes = [text(c, "class name") for c in classes]
        self.streams = dict(streams)
        for stream, spec in self.streams.items():
            if any(int(d) < 1 for d in spec.shape):
                raise ShardError(f"stream {stream!r} has per-frame shape {spec.shape}: every axis needs a size >= 1")
        self.fingerprint = json.loads(json.dumps(fingerprint, sort_keys=True, default=str))
        self.command = command
        try:
            self.out.mkdir(parents=True, exist_ok=True)
            probe = self.out / ".write-test"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as e:
            raise ShardError(f"output directory {self.out} is not writable: {e}") from e
        self._check_progress()

    def _check_progress(self) -> None:
        path = self.out / PROGRESS
        record = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "name": self.name,
            "fingerprint": self.fingerprint,
            "streams": {k: v.to_json() for k, v in self.streams.items()},
        }
        if path.exists():
            try:
                old = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError) as e:
                raise ShardError(f"{path}: unreadable progress record: {e}") from e
            if old != record:
                raise ShardError(
                    f"{self.out} holds a conversion with different source or arguments "
                    f"(see {path}); use another --out or delete it"
                )
        elif (self.out / MANIFEST).exists() or any(self.out.glob("shard-*.npz")):
            raise ShardError(f"{self.out} already holds a dataset that this run did not start; use another --out")
        else:
            atomic_write_json(path, record)

    @staticmethod
    def shard_name(index: int) -> str:
        return f"shard-{index:05d}"

    def read_sidecar(self, index: int) -> dict[str, Any] | None:
        """The finished shard's sidecar, or None if shard ``index`` is not (validly) finished."""
        stem = self.shard_name(index)
        npz, side = self.out / f"{stem}.npz", self.out / f"{stem}.json"
        if not side.exists():
            return None
        try:
            record = json.loads(side.read_text())
        except (OSError, json.JSONDecodeError):
            return None
        if record.get("samples") and (not npz.exists() or sha256_file(npz) != record.get("sha256")):
            return None
        return record

    def write_shard(self, index: int, samples: Sequence[Sample], rejected: Sequence[dict[str, str]]) -> dict[str, Any]:
        """Write shard ``index`` (npz first, then its sidecar; both atomic) and return the sidecar."""
        stem = self.shard_name(index)
        samples, rejected = self._in_range(samples, rejected)
        retry = [r["id"] for r in rejected if r.get("retry")]
        rejected = [{k: v for k, v in r.items() if k != "retry"} for r in rejected]
        record: dict[str, Any] = {
            "file": f"{stem}.npz" if samples else None,
            "index": index,
            "samples": len(samples),
            "frames": int(sum(s.length for s in samples)),
            "ids": [s.id for s in samples],
            "labels": [int(s.label) for s in samples],
            "lengths": [s.length for s in samples],
            "meta": {
                k: [_jsonable(s.meta.get(k)) for s in samples] for k in sorted({k for s in samples for k in s.meta})
            },
            "rejected": list(rejected),
            "sha256": None,
        }
        if retry:  # rejected for a reason of the environment (an OSError): the next run tries these again
            record["retry"] = retry
        if samples:
            record["sha256"] = atomic_write_npz(self.out / f"{stem}.npz", _shard_arrays(samples, self.streams))
        atomic_write_json(self.out / f"{stem}.json", record)
        return record

    def _in_range(
        self, samples: Sequence[Sample], rejected: Sequence[dict[str, Any]]
    ) -> tuple[list[Sample], list[dict[str, Any]]]:
        """Samples whose label is a class; the others join ``rejected`` (a label comes from the input, e.g. a name)."""
        ok, rejected = [], list(rejected)
        for s in samples:
            if not isinstance(s.id, str):
                raise ShardError(f"sample id {s.id!r} is {type(s.id).__name__}, not str")
            if (
                isinstance(s.label, (int, np.integer))
                and not isinstance(s.label, bool)
                and 0 <= s.label < len(self.classes)
            ):
                ok.append(s)
            else:
                rejected.append(
                    {"id": s.id, "reason": f"label {s.label!r} outside the classes 0..{len(self.classes) - 1}"}
                )
        return ok, rejected

    def finalize(
        self,
        num_shards: int,
        splits: dict[str, list[str]] | Callable[[list[dict[str, Any]]], dict[str, list[str]]],
        extra_rejected: Iterable[dict[str, str]] = (),
        info: dict[str, Any] | None = None,
        sidecars: Sequence[dict[str, Any] | None] | None = None,
        frame_range: bool = False,
    ) -> dict[str, Any]:
        """Assemble the manifest from the sidecars of shards 0..num_shards-1 and write it last.

        ``splits`` is a mapping, or a function of the per-sample records
        ``{"id", "label", "length", **meta}`` that returns one. ``sidecars`` are records this
        process already holds (from ``write_shard`` or a verified ``read_sidecar``); shards
        without one are read and verified (sha256) from disk.
        """
        given = list(sidecars or [])[:num_shards]
        given += [None] * (num_shards - len(given))
        sidecars = []
        for i in range(num_shards):
            rec = given[i] if given[i] is not None else self.read_sidecar(i)
            if rec is None:
                raise ShardError(f"{self.out}: shard {i} is not finished; cannot write the manifest")
            sidecars.append(rec)
        records = []
        for rec in sidecars:
            for j, sid in enumerate(rec["ids"]):
                r = {"id": sid, "label": rec["labels"][j], "length": rec["lengths"][j]}
                r.update({k: v[j] for k, v in rec["meta"].items()})
                records.append(r)
        ids = [r["id"] for r in records]
        if len(set(ids)) != len(ids):
            dup = sorted({i for i in ids if ids.count(i) > 1})[:5]
            raise ShardError(f"{self.out}: duplicate sample ids {dup}")
        split_map = splits(records) if callable(splits) else splits
        known = set(ids)
        for split, members in split_map.items():
            unknown = [m for m in members if m not in known]
            if unknown:
                raise ShardError(f"split {split!r} names unknown samples {unknown[:5]}")
            if len(set(members)) != len(members):
                raise ShardError(f"split {split!r} names a sample more than once")
        rejected = [r for rec in sidecars for r in rec["rejected"]] + list(extra_rejected)
        lengths = [int(r["length"]) for r in records]  # the range the training CLI's default T comes from
        for message in splits_lib.split_warnings(split_map, {r["id"]: r["label"] for r in records}, self.classes):
            warnings.warn(f"{self.out}: {message}", DatasetWarning, stacklevel=3)
        manifest = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "name": self.name,
            "classes": self.classes,
            "streams": {k: v.to_json() for k, v in self.streams.items()},
            "num_samples": len(records),
            "num_frames": int(sum(r["length"] for r in records)),
            "splits": {k: list(v) for k, v in split_map.items()},
            "rejected": rejected,
            "shards": [
                {"file": rec["file"], "sha256": rec["sha256"], "samples": rec["samples"], "frames": rec["frames"]}
                for rec in sidecars
                if rec["samples"]
            ],
            "info": {**(info or {}), **({"frames": [min(lengths), max(lengths)]} if frame_range and lengths else {})},
            "fingerprint": self.fingerprint,
            "provenance": _provenance(self.command),
        }
        atomic_write_json(self.out / MANIFEST, manifest)
        return manifest


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    return v


# --------------------------------------------------------------------------- conversion driver


def _convert_one(args: tuple[Callable[[Any], Sample], Any, str]) -> tuple[Sample | None, dict[str, Any] | None]:
    fn, item, item_id = args
    shown = display_name(item_id)
    if shown != item_id:
        return None, {"id": shown, "reason": "the name is not valid UTF-8 (rename it)"}
    try:
        return fn(item), None
    except RejectSample as e:
        return None, {"id": item_id, "reason": display_name(str(e))}
    except INPUT_ERRORS as e:
        reason = {"id": item_id, "reason": display_name(f"{type(e).__name__}: {e}")}
        if isinstance(e, RecursionError):
            reason["reason"] = "RecursionError: nested too deeply"
        elif isinstance(e, OSError) and not isinstance(e, UserError):
            reason["retry"] = True  # permissions, a file being replaced, ...: not a verdict on the input
        return None, reason


def _collect(
    results: Iterable[tuple[Sample | None, dict[str, str] | None]], on_item: Callable[[], None]
) -> tuple[list[Sample], list[dict[str, str]]]:
    """Converted items split into (samples, rejected records); ``on_item`` runs after each item."""
    samples, rejected = [], []
    for sample, rej in results:
        if sample is not None:
            samples.append(sample)
        else:
            rejected.append(rej)
        on_item()
    return samples, rejected


_progress: Any = None  # in a shard-level worker: the shared count of finished items (multiprocessing.Value)


def _init_shard_worker(counter: Any) -> None:
    global _progress
    _progress = counter


def _count_item() -> None:
    if _progress is not None:
        with _progress.get_lock():
            _progress.value += 1


def _convert_shard(
    args: tuple[DatasetWriter, int, list[tuple[Callable[[Any], Sample], Any, str]]],
) -> tuple[int, dict[str, Any]]:
    """A worker's whole shard: convert its jobs, write the shard, return (index, sidecar)."""
    writer, index, jobs = args
    samples, rejected = _collect(map(_convert_one, jobs), _count_item)
    return index, writer.write_shard(index, samples, rejected)


MAX_WORKERS_PER_CORE = 4  # --workers beyond this many per core only adds processes


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def convert(
    items: Sequence[Any],
    fn: Callable[[Any], Sample],
    writer: DatasetWriter,
    *,
    splits: dict[str, list[str]] | Callable[[list[dict[str, Any]]], dict[str, list[str]]],
    item_id: Callable[[Any], str] = str,
    shard_size: int = 1000,
    workers: int = 1,
    extra_rejected: Iterable[dict[str, str]] = (),
    info: dict[str, Any] | None = None,
    progress: bool = True,
    desc: str = "converting",
    frame_range: bool = False,
) -> dict[str, Any]:
    """Convert ``items`` with ``fn`` into shards of ``shard_size``, skipping finished shards.

    ``fn`` must be picklable for ``workers > 1`` (a module-level function or a
    ``functools.partial`` of one). It returns a ``Sample`` or raises ``RejectSample`` or one
    of ``INPUT_ERRORS`` (a ``UserError`` such as a converter's format error, ``OSError``,
    ``UnicodeDecodeError``): the item is then recorded in ``rejected`` with the reason and
    the run goes on. Any other exception is a bug in ``fn``: it propagates with its
    traceback; finished shards stay finished (re-running resumes), no shard is half written.

    With ``workers > 1`` and at least 2 unfinished shards per worker, each worker converts
    and writes whole shards (nothing but the sidecar comes back: no samples through pipes,
    no serial writer; memory: one shard per worker). With fewer shards the items are spread
    over the workers and this process writes each shard (memory: the shard being collected
    plus at most one more shard's samples arriving meanwhile).
    """
    if shard_size < 1 or workers < 1:
        raise ShardError(f"shard_size and workers must be >= 1, got {shard_size} and {workers}")
    num_shards = max(1, -(-len(items) // shard_size))
    sidecars = [writer.read_sidecar(i) for i in range(num_shards)]  # verified once, reused by finalize
    sidecars = [None if rec is not None and rec.get("retry") else rec for rec in sidecars]  # OSError rejections: again
    todo = [i for i in range(num_shards) if sidecars[i] is None]
    shard_items = lambda i: items[i * shard_size : (i + 1) * shard_size]  # noqa: E731
    # never more processes than items to convert, nor than MAX_WORKERS_PER_CORE per core
    workers = max(1, min(workers, sum(len(shard_items(i)) for i in todo), MAX_WORKERS_PER_CORE * _cores()))
    done_items = sum(len(shard_items(i)) for i in range(num_shards) if sidecars[i])
    if progress:
        from tqdm.auto import tqdm  # imported only when shown (its import is a tenth of a second)

        bar = tqdm(total=len(items), initial=done_items, desc=desc, unit="file", dynamic_ncols=True)
    else:
        bar = None
    pool = None
    shard_level = workers > 1 and len(todo) >= 2 * workers
    if workers > 1 and todo:
        import multiprocessing as mp

        # fork is fastest, but forking a process that runs JAX threads can deadlock: then use
        # a forkserver (a clean process that forks the workers).
        method = (
            "fork"
            if sys.platform == "linux" and "jax" not in sys.modules
            else "forkserver"
            if sys.platform != "win32"
            else "spawn"
        )
        ctx = mp.get_context(method)
        if shard_level:
            counter = ctx.Value("q", 0)
            pool = ctx.Pool(workers, initializer=_init_shard_worker, initargs=(counter,))
        else:
            pool = ctx.Pool(workers)

    def shard_jobs(index: int) -> list[tuple[Callable[[Any], Sample], Any, str]]:
        return [(fn, it, item_id(it)) for it in shard_items(index)]

    ahead = threading.Semaphore(shard_size)  # jobs handed to the pool and not yet collected here
    stop = threading.Event()

    def bounded(jobs: Iterable[Any]) -> Iterator[Any]:
        # the pool's feeder thread pulls jobs from this; it waits while a shard's worth is in flight
        for job in jobs:
            while not ahead.acquire(timeout=0.1):
                if stop.is_set():
                    return
            yield job

    ok = False
    try:
        if shard_level:
            results = pool.imap_unordered(_convert_shard, ((writer, i, shard_jobs(i)) for i in todo))

            def show_count() -> None:
                if bar is not None:
                    bar.update(done_items + counter.value - bar.n)

            for _ in todo:
                while True:
                    try:
                        index, record = results.next(timeout=0.2)
                        break
                    except mp.TimeoutError:  # a shard is still running: show the items done so far
                        show_count()
                sidecars[index] = record
                show_count()
        else:
            all_jobs = (job for index in todo for job in shard_jobs(index))
            if pool is not None:
                # One stream of jobs over all unfinished shards: the workers go on with the next shard
                # while this process writes the last one, at most one shard ahead (memory: two shards).
                chunksize = max(1, min(16, shard_size // (4 * workers)))
                results = pool.imap(_convert_one, bounded(all_jobs), chunksize=chunksize)
            else:
                results = map(_convert_one, all_jobs)

            def collected() -> None:
                ahead.release()
                if bar is not None:
                    bar.update(1)

            for index in todo:
                samples, rejected = _collect(itertools.islice(results, len(shard_items(index))), collected)
                sidecars[index] = writer.write_shard(index, samples, rejected)
                del samples  # one shard in this process at a time
        ok = True
    finally:
        stop.set()
        if bar is not None:
            bar.close()
        if pool is not None:
            if ok:
                pool.close()
            else:
                pool.terminate()  # an error or ^C: do not wait for the jobs still queued
            pool.join()
    return writer.finalize(
        num_shards, splits, extra_rejected=extra_rejected, info=info, sidecars=sidecars, frame_range=frame_range
    )
