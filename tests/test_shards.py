"""The shard format: round trip, ragged lengths, atomic and resumable writes, corruption errors."""

import io
import json

import numpy as np
import pytest

from conftest import make_tiny_dataset
from jaxgest.data import pipeline as data
from jaxgest.data import reader, shards
from jaxgest.errors import UserError


def _writer(path, **kw):
    return shards.DatasetWriter(
        path,
        name="t",
        classes=["a", "b"],
        streams={"x": shards.StreamSpec((2, 3))},
        fingerprint=kw.pop("fingerprint", {"v": 1}),
        **kw,
    )


def _sample(i, length):
    return shards.Sample(
        f"id{i}",
        i % 2,
        {"x": np.arange(length * 6, dtype=np.float32).reshape(length, 2, 3) + i},
        {"subject": i, "name": f"n{i}"},
    )


def test_round_trip_ragged(tmp_path):
    lengths = [1, 7, 3, 12, 5]
    samples = {f"id{i}": _sample(i, l) for i, l in enumerate(lengths)}
    m = shards.convert(
        list(range(5)),
        lambda i: samples[f"id{i}"],
        _writer(tmp_path),
        item_id=lambda i: f"id{i}",
        splits={"train": ["id0", "id3"], "test": ["id1", "id2", "id4"]},
        shard_size=2,
        progress=False,
    )
    assert m["num_samples"] == 5 and len(m["shards"]) == 3 and m["num_frames"] == sum(lengths)
    ds = reader.open_dataset(tmp_path)
    assert list(ds.ids) == [f"id{i}" for i in range(5)]
    assert list(ds.lengths) == lengths and list(ds.meta["subject"]) == [0, 1, 2, 3, 4]
    assert list(ds.meta["name"]) == [f"n{i}" for i in range(5)]
    streams, labels, idx = data.load_split(ds, "test", ["x"])
    assert list(idx) == [1, 2, 4] and list(labels) == [1, 0, 0]
    for pos, i in enumerate(idx):
        np.testing.assert_array_equal(streams["x"][pos], samples[f"id{i}"].streams["x"].reshape(lengths[i], 6))


def test_rejected_and_manifest_fields(tmp_path):
    def fn(i):
        if i == 2:
            raise shards.RejectSample("broken on purpose")
        if i == 3:
            raise UserError("cannot parse")  # a converter's format error
        return _sample(i, 4)

    m = shards.convert(
        list(range(5)),
        fn,
        _writer(tmp_path, command=["python", "-m", "x"]),
        item_id=lambda i: f"id{i}",
        splits=lambda recs: {"all": [r["id"] for r in recs]},
        progress=False,
    )
    assert m["rejected"] == [
        {"id": "id2", "reason": "broken on purpose"},
        {"id": "id3", "reason": "UserError: cannot parse"},
    ]
    assert m["splits"]["all"] == ["id0", "id1", "id4"]
    assert m["provenance"]["command"] == ["python", "-m", "x"] and "numpy" in m["provenance"]["versions"]
    assert m["streams"] == {"x": {"shape": [None, 2, 3], "dtype": "float32"}}
    assert all(len(s["sha256"]) == 64 for s in m["shards"])
    assert not list(tmp_path.glob("*.tmp"))


def test_resume_skips_finished_shards(tmp_path):
    calls = []

    def fn(i):
        calls.append(i)
        if i == 4 and len(calls) < 10:
            raise KeyboardInterrupt  # the run dies in shard 2
        return _sample(i, 3)

    with pytest.raises(KeyboardInterrupt):
        shards.convert(
            list(range(6)), fn, _writer(tmp_path), splits={}, item_id=lambda i: f"id{i}", shard_size=2, progress=False
        )
    assert not (tmp_path / "manifest.json").exists()
    with pytest.raises(reader.DatasetError, match="unfinished conversion"):
        reader.open_dataset(tmp_path)
    calls.clear()
    calls.extend([None] * 10)  # let item 4 through now
    m = shards.convert(
        list(range(6)), fn, _writer(tmp_path), splits={}, item_id=lambda i: f"id{i}", shard_size=2, progress=False
    )
    assert calls[10:] == [4, 5]  # shards 0 and 1 were not converted again
    assert m["num_samples"] == 6


def _buggy_job(i):
    """A per-item function with a bug at item 4 (module level: worker processes receive it by reference)."""
    if i == 4:
        return {}["missing"]  # KeyError: the converter's fault, not the input's
    return _sample(i, 3)


@pytest.mark.parametrize(
    "workers, shard_size", [(1, 2), (2, 1), (2, 3)], ids=["in_process", "shard_level", "item_level"]
)
def test_a_converter_bug_propagates_and_keeps_finished_shards(tmp_path, workers, shard_size):
    kw = dict(item_id=lambda i: f"id{i}", splits={}, shard_size=shard_size, workers=workers, progress=False)
    with pytest.raises(KeyError, match="missing"):
        shards.convert(list(range(6)), _buggy_job, _writer(tmp_path), **kw)
    assert not (tmp_path / "manifest.json").exists()
    bad = 4 // shard_size  # the shard holding the bug: never written, not even in part
    assert not list(tmp_path.glob(f"shard-{bad:05d}.*"))
    for side in tmp_path.glob("shard-*.json"):  # whatever finished is whole and verified
        assert _writer(tmp_path).read_sidecar(int(side.stem[6:])) is not None
    if workers == 1:
        assert sorted(p.name for p in tmp_path.glob("shard-*.npz")) == ["shard-00000.npz", "shard-00001.npz"]


@pytest.mark.parametrize("bug", [KeyError("k"), IndexError("i"), ValueError("v"), TypeError("t")], ids=repr)
def test_only_input_errors_become_rejected_samples(tmp_path, bug):
    def fn(i):
        if i == 1:
            raise bug
        return _sample(i, 2)

    with pytest.raises(type(bug)):
        shards.convert(list(range(3)), fn, _writer(tmp_path), item_id=lambda i: f"id{i}", splits={}, progress=False)
    inputs = [
        shards.RejectSample("r"),
        UserError("u"),
        FileNotFoundError("f"),
        UnicodeDecodeError("ascii", b"\xff", 0, 1, "x"),
    ]

    def bad_input(i):
        raise inputs[i]

    m = shards.convert(
        list(range(4)), bad_input, _writer(tmp_path / "ok"), item_id=lambda i: f"id{i}", splits={}, progress=False
    )
    assert [r["reason"].split(":")[0] for r in m["rejected"]] == [
        "r",
        "UserError",
        "FileNotFoundError",
        "UnicodeDecodeError",
    ]
    assert issubclass(shards.ShardError, UserError)


def test_other_arguments_in_out_dir_is_an_error(tmp_path):
    shards.convert(
        [0], lambda i: _sample(i, 2), _writer(tmp_path), splits={}, item_id=lambda i: f"id{i}", progress=False
    )
    with pytest.raises(shards.ShardError, match="different source or arguments"):
        _writer(tmp_path, fingerprint={"v": 2})


def test_atomic_rewrite_leaves_whole_file(tmp_path):
    target = tmp_path / "f.bin"
    shards.atomic_write_bytes(target, b"old")

    with pytest.raises(TypeError):
        shards.atomic_write_bytes(target, object())  # fails mid-write
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.bin"]  # no temp file left behind
    shards.atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"new"


def test_corrupt_shard_is_named(tmp_path):
    make_tiny_dataset(tmp_path, n=20)
    shard = tmp_path / "shard-00000.npz"
    raw = bytearray(shard.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    shard.write_bytes(bytes(raw))
    with pytest.raises(reader.DatasetError, match="shard-00000.npz.*sha256"):
        reader.open_dataset(tmp_path)
    with pytest.raises(reader.DatasetError, match="shard-00000.npz"):
        ds = reader.open_dataset(tmp_path, verify=False)
        data.load_split(ds, "train", ["x3d"])


def test_manifest_mismatch_is_named(tmp_path):
    make_tiny_dataset(tmp_path, n=20)
    mpath = tmp_path / "manifest.json"
    m = json.loads(mpath.read_text())
    m["streams"]["x3d"]["shape"] = [None, 2, 25, 3]
    mpath.write_text(json.dumps(m))
    with pytest.raises(reader.DatasetError, match=r"shard-00000.npz: stream 'x3d' has shape"):
        reader.open_dataset(tmp_path)
    m["streams"]["x3d"]["shape"] = [None, 1, 4, 3]
    m["shards"][1]["file"] = "shard-00009.npz"
    mpath.write_text(json.dumps(m))
    with pytest.raises(reader.DatasetError, match="shard-00009.npz: shard listed in the manifest is missing"):
        reader.open_dataset(tmp_path)


def test_unknown_split_lists_available(tiny_dataset):
    ds = reader.open_dataset(tiny_dataset)
    with pytest.raises(reader.DatasetError, match=r"no split 'xsub_train'; available: \['test', 'train'\]"):
        ds.split_indices("xsub_train")


def test_each_shard_is_hashed_once_per_run(tmp_path, monkeypatch):
    hashed = []
    real = shards.atomic_write_npz

    def spy_sha(path, *a, **k):
        hashed.append(("read", path.name))
        return shards.sha256_file.__wrapped__(path, *a, **k)

    spy_sha.__wrapped__ = shards.sha256_file
    monkeypatch.setattr(shards, "sha256_file", spy_sha)
    monkeypatch.setattr(
        shards, "atomic_write_npz", lambda p, arrays: hashed.append(("write", p.name)) or real(p, arrays)
    )
    samples = {f"id{i}": _sample(i, 3 + i) for i in range(5)}
    kw = dict(item_id=lambda i: f"id{i}", splits={}, shard_size=2, progress=False)
    m = shards.convert(list(range(5)), lambda i: samples[f"id{i}"], _writer(tmp_path), **kw)
    assert hashed == [("write", f"shard-0000{i}.npz") for i in range(3)]  # finalize re-reads nothing
    assert [s["sha256"] for s in m["shards"]] == [
        shards.sha256_file.__wrapped__(tmp_path / s["file"]) for s in m["shards"]
    ]
    (tmp_path / "manifest.json").unlink()
    (tmp_path / "shard-00002.json").unlink()  # resume: shard 2 again, shards 0 and 1 verified once each
    hashed.clear()
    shards.convert(list(range(5)), lambda i: samples[f"id{i}"], _writer(tmp_path), **kw)
    assert sorted(hashed) == [("read", "shard-00000.npz"), ("read", "shard-00001.npz"), ("write", "shard-00002.npz")]
    ds = reader.open_dataset(tmp_path)
    assert list(ds.lengths) == [3, 4, 5, 6, 7]


def _encode_shard(samples, streams) -> bytes:
    """The .npz bytes of one shard as np.savez writes them in memory."""
    buf = io.BytesIO()
    np.savez(buf, **shards._shard_arrays(samples, streams))
    return buf.getvalue()


def test_npz_written_to_disk_is_the_in_memory_archive(tmp_path):
    samples = [_sample(i, 2 + i) for i in range(4)]
    spec = {"x": shards.StreamSpec((2, 3))}
    digest = shards.atomic_write_npz(tmp_path / "a.npz", shards._shard_arrays(samples, spec))
    raw = (tmp_path / "a.npz").read_bytes()
    assert digest == shards.sha256_file(tmp_path / "a.npz")
    with np.load(tmp_path / "a.npz") as z, np.load(__import__("io").BytesIO(_encode_shard(samples, spec))) as y:
        assert sorted(z.files) == sorted(y.files) and all(np.array_equal(z[k], y[k]) for k in z.files)
    assert len(raw) == len(_encode_shard(samples, spec))


def _picklable_job(i):
    """A module-level per-item function (worker processes receive it by reference)."""
    if i == 5:
        raise shards.RejectSample("broken on purpose")
    return _sample(i, 2 + i % 4)


@pytest.mark.parametrize("shard_size", [2, 6], ids=["shard_level", "item_level"])  # 6 shards / 2 for 2 workers
def test_two_workers_write_the_same_dataset_as_one(tmp_path, shard_size):
    kw = dict(item_id=lambda i: f"id{i}", splits=lambda recs: {"all": [r["id"] for r in recs]}, shard_size=shard_size)
    one = shards.convert(list(range(12)), _picklable_job, _writer(tmp_path / "w1"), progress=False, **kw)
    two = shards.convert(list(range(12)), _picklable_job, _writer(tmp_path / "w2"), workers=2, progress=True, **kw)
    assert two["shards"] == one["shards"] and two["rejected"] == one["rejected"] == [
        {"id": "id5", "reason": "broken on purpose"}
    ]
    assert two["splits"] == one["splits"] and len(one["shards"]) == 12 // shard_size
    for rec in one["shards"]:
        assert (tmp_path / "w1" / rec["file"]).read_bytes() == (tmp_path / "w2" / rec["file"]).read_bytes()
