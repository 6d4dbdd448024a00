"""Custom-arrays converter (every error case) and the MSR Action3D reader that feeds it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from data_prep import arrays, msr_action3d
from data_prep.arrays import ArraysError
from jaxgest.errors import DatasetWarning


def _arrays(n: int = 12, t: int = 9, k: int = 3, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    lengths = rng.integers(2, t + 1, n)
    x = rng.normal(size=(n, t, 4, 3)).astype(np.float32)
    for i, n_t in enumerate(lengths):
        x[i, n_t:] = np.nan  # padding may hold anything: it is never stored
    return {
        "x": x,
        "y": np.arange(n) % k,
        "lengths": lengths,
        "classes": np.array([f"c{j}" for j in range(k)]),
        "ids": np.array([f"seq{i:02d}" for i in range(n)]),
    }


def _save(tmp_path: Path, name: str = "d.npz", **keys: np.ndarray) -> Path:
    path = tmp_path / name
    np.savez(path, **keys)
    return path


def _stored(out: Path) -> dict[str, np.ndarray]:
    m = json.loads((out / "manifest.json").read_text())
    result = {}
    for sh in m["shards"]:
        with np.load(out / sh["file"]) as z:
            off = z["offsets"]
            for j, sid in enumerate(z["ids"]):
                result[str(sid)] = z["stream/x"][off[j] : off[j + 1]]
    return result


def test_convert_with_splits_and_meta(tmp_path):
    d = _arrays()
    d["split"] = np.array(["train" if i % 3 else "test" for i in range(12)])
    d["meta_subject"] = np.arange(12) // 2
    d["meta_camera"] = np.array([f"cam{i % 2}" for i in range(12)])
    d["rejected_ids"] = np.array(["seq99"])
    d["rejected_reasons"] = np.array(["broken file"])
    out = tmp_path / "out"
    m = arrays.convert_arrays(_save(tmp_path, **d), out, progress=False, shard_size=5)
    assert m["classes"] == ["c0", "c1", "c2"] and m["num_samples"] == 12 and len(m["shards"]) == 3
    assert m["streams"] == {"x": {"shape": [None, 4, 3], "dtype": "float32"}}
    assert m["splits"]["test"] == [f"seq{i:02d}" for i in range(0, 12, 3)] and len(m["splits"]["train"]) == 8
    assert m["rejected"] == [{"id": "seq99", "reason": "broken file"}]
    assert m["num_frames"] == int(d["lengths"].sum())  # ragged: the padding is stripped
    assert m["info"]["frames"] == [int(d["lengths"].min()), int(d["lengths"].max())]  # the training CLI's T hint
    stored = _stored(out)
    for i in range(12):
        np.testing.assert_array_equal(stored[f"seq{i:02d}"], d["x"][i, : d["lengths"][i]])
    side = json.loads((out / "shard-00001.json").read_text())
    assert side["meta"]["subject"] == [2, 3, 3, 4, 4] and side["meta"]["camera"][0] == "cam1"
    assert side["meta"]["index"] == [5, 6, 7, 8, 9] and side["labels"] == [2, 0, 1, 2, 0]
    from jaxgest.data import pipeline as data
    from jaxgest.data import reader

    streams, labels, _ = data.load_split(reader.open_dataset(out), "test", ["x"])
    assert streams["x"].values.shape == (int(d["lengths"][::3].sum()), 12) and labels.tolist() == [0, 0, 0, 0]


def test_minimal_npz_and_test_fraction(tmp_path):
    x = np.random.default_rng(1).normal(size=(20, 5, 6))
    y = np.arange(20) % 2
    path = _save(tmp_path, x=x, y=y)
    with pytest.warns(DatasetWarning, match=r"all 20 samples are in split 'train'.*--test_fraction 0\.2"):
        m = arrays.convert_arrays(path, tmp_path / "a", progress=False)
    assert m["classes"] == ["0", "1"] and m["splits"] == {"train": [f"{i:02d}" for i in range(20)]}
    assert m["num_frames"] == 100 and m["streams"]["x"]["shape"] == [None, 6]
    m1 = arrays.convert_arrays(path, tmp_path / "b", test_fraction=0.2, seed=4, progress=False)
    m2 = arrays.convert_arrays(path, tmp_path / "c", test_fraction=0.2, seed=4, progress=False)
    assert m1["splits"] == m2["splits"] and len(m1["splits"]["test"]) == 4
    assert sorted(int(i) % 2 for i in m1["splits"]["test"]) == [0, 0, 1, 1]  # per class
    arrays.main(["--npz", str(path), "--out", str(tmp_path / "d"), "--test_fraction", "0.5", "--no_progress"])
    assert len(json.loads((tmp_path / "d" / "manifest.json").read_text())["splits"]["test"]) == 10


def test_without_a_split_the_cli_warns_in_one_line_naming_test_fraction(tmp_path, capsys):
    path = _save(tmp_path, x=np.zeros((4, 3, 2)), y=np.arange(4) % 2)
    assert arrays.main(["--npz", str(path), "--out", str(tmp_path / "o"), "--no_progress"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"warning: {tmp_path / 'o'}: all 4 samples are in split 'train'")
    assert "--test_fraction" in err[0]
    assert (
        arrays.main(["--npz", str(path), "--out", str(tmp_path / "p"), "--test_fraction", "0.5", "--no_progress"]) == 0
    )
    assert capsys.readouterr().err == ""  # a held-out test split: nothing to warn about


def test_string_labels_become_classes(tmp_path):
    x = np.random.default_rng(0).normal(size=(6, 4, 3))
    names = np.array(["wave", "clap", "wave", "point", "clap", "wave"])
    path = _save(tmp_path, x=x, y=names, split=np.array(["train", "train", "test", "train", "test", "test"]))
    m = arrays.convert_arrays(path, tmp_path / "a", progress=False)
    assert m["classes"] == ["clap", "point", "wave"]  # sorted distinct names, stored in the manifest
    from jaxgest.data import reader

    ds = reader.open_dataset(tmp_path / "a")
    assert [ds.classes[k] for k in ds.labels] == names.tolist()
    # with 'classes', string labels take its order; bytes are decoded
    path = _save(
        tmp_path, x=x, y=names.astype("S"), classes=np.array(["wave", "point", "clap"]), split=np.array(["a"] * 6)
    )
    loaded = arrays.load_arrays(path)
    assert loaded["classes"] == ["wave", "point", "clap"] and loaded["y"].tolist() == [0, 2, 0, 1, 2, 0]
    for bad, message in (
        (dict(classes=np.array(["wave", "clap"])), r"'y' names 1 class\(es\) not in 'classes', e.g. \['point'\]"),
        (dict(y=np.array(["wave", "", "a", "b", "c", "d"])), r"'y'\[1\] is an empty class name"),
    ):
        path = _save(tmp_path, **{"x": x, "y": names, **bad})
        with pytest.raises(ArraysError, match=message):
            arrays.load_arrays(path)


def test_a_hold_out_that_leaves_a_class_without_test_samples_warns(tmp_path):
    y = np.array([0] * 10 + [1])  # class 1 has one sample: round(0.2 x 1) = 0 of it is held out
    path = _save(tmp_path, x=np.zeros((11, 2, 1)), y=y, classes=np.array(["many", "single"]))
    with pytest.warns(
        DatasetWarning, match=r"--test_fraction 0\.2 holds out no sample of 1 of the 2 classes.*'single' \(1\)"
    ):
        m = arrays.convert_arrays(path, tmp_path / "a", test_fraction=0.2, progress=False)
    assert len(m["splits"]["test"]) == 2


def _bad(**changes):
    d = _arrays()
    for k, v in changes.items():
        if v is None:
            del d[k]
        else:
            d[k] = v
    return d


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"x": None}, "missing key 'x'"),
        ({"y": None}, "missing key 'y'"),
        ({"x": np.array(["a", "b"])}, "'x' must be a numeric (N, T, ...)"),
        ({"x": np.zeros(12)}, "'x' must be a numeric (N, T, ...)"),
        ({"y": np.zeros(11, int)}, "'y' must be (12,) integers"),
        ({"y": np.zeros(12)}, "'y' must be (12,) integers"),
        ({"lengths": np.full(11, 3)}, "'lengths' must be (12,)"),
        ({"lengths": np.full(12, 10)}, "'lengths'[0] = 10 outside 1..9"),
        ({"lengths": np.zeros(12, int)}, "'lengths'[0] = 0"),
        ({"y": np.arange(12) % 3 + 1}, "'y'[2] = 3 outside the classes 0..2"),
        ({"y": -np.ones(12, int)}, "'y'[0] = -1 outside"),
        ({"classes": np.array(["a", "a", "b"])}, "'classes' has duplicate names"),
        ({"classes": np.arange(3)}, "'classes' must be (K,) strings"),
        ({"ids": np.array(["s"] * 12)}, "'ids' not unique"),
        ({"ids": np.arange(12)}, "'ids' must be (12,) strings"),
        ({"split": np.array(["train"] * 11)}, "'split' must be (12,) strings"),
        ({"split": np.array(["train"] * 11 + [""])}, "'split' has empty names"),
        ({"labels": np.arange(12)}, "unknown keys ['labels']"),
        ({"meta_subject": np.arange(11)}, "'meta_subject' must be (12,)"),
        ({"meta_index": np.arange(12)}, "'meta_index' is reserved"),
        ({"rejected_ids": np.array(["a"])}, "'rejected_ids' and 'rejected_reasons' go together"),
    ],
)
def test_errors_name_the_key(tmp_path, changes, message):
    path = _save(tmp_path, **_bad(**changes))
    with pytest.raises(ArraysError) as e:
        arrays.convert_arrays(path, tmp_path / "out", progress=False)
    assert message in str(e.value) and str(path) in str(e.value)
    assert not (tmp_path / "out").exists()  # validated before anything is written


@pytest.mark.parametrize("value, missing", [(np.inf, "nan"), (1e39, "nan"), (np.nan, "none"), (np.inf, "none")])
def test_non_finite_values_in_valid_frames(tmp_path, value, missing):
    d = _arrays()
    d["x"] = d["x"].astype(np.float64)
    d["x"][5, d["lengths"][5] - 1, 2, 1] = value
    what = "NaN or inf" if missing == "none" else "inf"
    with pytest.raises(ArraysError, match=rf"'x' has {what} .* sample 5 \('seq05'\) frame"):
        arrays.convert_arrays(_save(tmp_path, **d), tmp_path / "out", progress=False, missing=missing)


def test_other_errors(tmp_path):
    path = _save(tmp_path, **_bad(split=np.array(["train"] * 12)))
    with pytest.raises(ArraysError, match="has 'split'; --test_fraction"):
        arrays.convert_arrays(path, tmp_path / "out", test_fraction=0.2, progress=False)
    obj = tmp_path / "obj.npz"
    np.savez(obj, x=np.array([np.zeros((2, 3)), np.zeros((3, 3))], dtype=object), y=np.zeros(2, int))
    with pytest.raises(ArraysError, match="not a readable .npz"):
        arrays.load_arrays(obj)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ArraysError, match="junk.npz"):
        arrays.load_arrays(tmp_path / "junk.npz")


# --------------------------------------------------------------------------- MSR Action3D reader


def _msr_file(path: Path, frames: int, seed: int, zero_frames: tuple[int, ...] = ()) -> np.ndarray:
    """A file in the dataset's format: 20 lines 'x y z c' per frame."""
    rng = np.random.default_rng(seed)
    a = np.concatenate([rng.normal(0, 0.4, (frames, 20, 3)) + [0, 0, 2.7], rng.uniform(0, 1, (frames, 20, 1))], -1)
    a[list(zero_frames)] = 0
    path.write_text("".join(f"{x:f} {y:f} {z:f} {c:f}\n" for x, y, z, c in a.reshape(-1, 4)))
    return np.round(a, 6)


def test_msr_action3d_reader(tmp_path):
    src = tmp_path / "msr"
    src.mkdir()
    good = {}
    for a, s, e in [(1, 1, 1), (1, 2, 1), (2, 3, 2), (20, 10, 3)]:
        good[f"a{a:02d}_s{s:02d}_e{e:02d}"] = _msr_file(
            src / f"a{a:02d}_s{s:02d}_e{e:02d}_skeleton3D.txt", 12 + a, a + s, zero_frames=(0, 5) if a == 2 else ()
        )
    _msr_file(src / "a03_s01_e01_skeleton3D.txt", 30, 7, zero_frames=tuple(range(25)))  # 5 tracked frames
    (src / "a04_s01_e01_skeleton3D.txt").write_text("0.1 0.2 0.3 1.0\n" * 21)  # not whole frames
    (src / "a05_s01_e01_skeleton3D.txt").write_text("0.1 nope 0.3 1.0\n" * 20)
    _msr_file(src / "a06_s01_e01_skeleton3D.txt", 15, 3)  # fine, but not in the paper's list
    (src / "files_used_in_cvpr12_paper.txt").write_text("\n".join([*good, "a03_s01_e01", "a04_s01_e01", "a05_s01_e01"]))
    d = msr_action3d.build_arrays(src)
    assert d["ids"].tolist() == sorted(good)
    assert d["split"].tolist() == ["train", "test", "train", "test"]  # subjects 1 3 5 7 9 train
    assert d["y"].tolist() == [0, 0, 1, 19] and len(d["classes"]) == 20
    assert d["meta_subject"].tolist() == [1, 2, 3, 10]
    reasons = dict(zip(d["rejected_ids"].tolist(), d["rejected_reasons"].tolist()))
    assert set(reasons) == {"a03_s01_e01", "a04_s01_e01", "a05_s01_e01", "a06_s01_e01"}
    assert "5 tracked frames" in reasons["a03_s01_e01"] and "not a whole number of frames" in reasons["a04_s01_e01"]
    assert "non-numeric" in reasons["a05_s01_e01"] and "not in files_used" in reasons["a06_s01_e01"]
    # all-zero frames dropped, centred on the first frame's hip centre, confidence not kept
    raw = good["a02_s03_e02"]
    kept = np.delete(raw, [0, 5], axis=0)[..., :3]
    i = d["ids"].tolist().index("a02_s03_e02")
    assert d["lengths"][i] == 14 - 2 and d["x"].shape[2:] == (20, 3)
    np.testing.assert_allclose(d["x"][i, : d["lengths"][i]], kept - kept[0, msr_action3d.HIP_CENTER], atol=1e-6)
    assert np.all(d["x"][i, d["lengths"][i] :] == 0)
    everything = msr_action3d.build_arrays(src, file_list=None)
    assert "a06_s01_e01" in everything["ids"].tolist()
    # the worked example end to end: reader -> .npz -> arrays converter
    msr_action3d.main(["--src", str(src), "--out", str(tmp_path / "msr.npz")])
    m = arrays.convert_arrays(tmp_path / "msr.npz", tmp_path / "shards", progress=False)
    assert m["splits"] == {"test": ["a01_s02_e01", "a20_s10_e03"], "train": ["a01_s01_e01", "a02_s03_e02"]}
    assert len(m["rejected"]) == 4 and m["num_frames"] == int(d["lengths"].sum())
    with pytest.raises(msr_action3d.MSRError, match="no aAA_sSS_eEE"):
        msr_action3d.build_arrays(tmp_path / "shards")
