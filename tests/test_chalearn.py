"""ChaLearn IsoGD converter: list files, class map, a small keypoint tree cut from the real OpenPose fixture."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from data_prep import chalearn
from data_prep.chalearn import ChaLearnError
from data_prep.openpose import read_sequence

FIXTURE = Path(__file__).parent / "data" / "openpose" / "psl_good"


def _video(keypoints: Path, rel: str, start: int, n: int = 5) -> None:
    """KEYPOINTS/<rel>/ with n consecutive fixture frame files renamed as OpenPose names them."""
    d = keypoints / rel
    d.mkdir(parents=True)
    for f in sorted(FIXTURE.glob("*_keypoints.json"))[start : start + n]:
        shutil.copy(f, d / f"{Path(rel).name}_{f.name}")


@pytest.fixture()
def isogd(tmp_path: Path) -> dict[str, Path]:
    lists, kp = tmp_path / "lists", tmp_path / "keypoints"
    lists.mkdir()
    (lists / "train_list.txt").write_text(
        "train/001/M_00001.avi train/001/K_00001.avi 10\n"
        "train/001/M_00002.avi train/001/K_00002.avi 12\n"
        "train/001/M_00003.avi train/001/K_00003.avi 99\n"  # a class that is not kept
        "train/002/M_00101.avi train/002/K_00101.avi 12\n"  # keypoints missing
        "\n"
        "train/002/M_00102.avi train/002/K_00102.avi 10\n"
    )
    (lists / "valid_list.txt").write_text("valid/001/M_00001.avi valid/001/K_00001.avi 12\n")
    (lists / "test_list.txt").write_text(  # unlabelled, as first released
        "test/001/M_00001.avi test/001/K_00001.avi\ntest/001/M_00002.avi test/001/K_00002.avi\n"
    )
    for i, rel in enumerate(
        [
            "train/001/M_00001",
            "train/001/M_00002",
            "train/001/M_00003",
            "train/002/M_00102",
            "valid/001/M_00001",
            "test/001/M_00001",
            "test/001/M_00002",
        ]
    ):
        _video(kp, rel, start=7 * i)
    classes = tmp_path / "helicopter.txt"
    classes.write_text("# IsoGD label id -> name\n12 Land\n10 HoldOver\n")
    return {"lists": lists, "keypoints": kp, "classes": classes, "out": tmp_path / "out"}


def test_convert_with_classes(isogd):
    m = chalearn.convert_chalearn(
        isogd["lists"], isogd["keypoints"], isogd["out"], classes=isogd["classes"], progress=False
    )
    assert m["classes"] == ["Land", "HoldOver"]  # file order: id 12 -> 0, id 10 -> 1
    assert m["splits"] == {
        "train": ["train/001/M_00001", "train/001/M_00002", "train/002/M_00102"],
        "valid": ["valid/001/M_00001"],
        "test": [],
    }
    rejected = {r["id"]: r["reason"] for r in m["rejected"]}
    assert set(rejected) == {"train/002/M_00101", "test/001/M_00001", "test/001/M_00002"}
    assert "no keypoint directory" in rejected["train/002/M_00101"]
    assert "no label" in rejected["test/001/M_00001"]
    assert m["info"]["other_classes"] == {"train": 1, "valid": 0, "test": 0}
    side = json.loads((isogd["out"] / "shard-00000.json").read_text())
    labels = dict(zip(side["ids"], side["labels"]))
    assert labels == {"train/001/M_00001": 1, "train/001/M_00002": 0, "train/002/M_00102": 1, "valid/001/M_00001": 0}
    j = side["ids"].index("train/001/M_00002")
    assert side["meta"]["isogd_label"][j] == 12 and side["meta"]["depth"][j] == "train/001/K_00002.avi"
    # fixture frames 8, 9, 11, 12, 13: frame 10 is missing
    assert side["meta"]["frames_first"][j] == 8 and side["meta"]["frames_last"][j] == 13
    assert side["meta"]["missing_frames"][j] == 1
    with np.load(isogd["out"] / "shard-00000.npz") as z:
        off, ids = z["offsets"], list(z["ids"])
        k = ids.index("train/001/M_00002")
        stored = z["stream/openpose"][off[k] : off[k + 1]]
    np.testing.assert_array_equal(stored, read_sequence(isogd["keypoints"] / "train/001/M_00002").openpose())


def test_cli_all_classes(isogd):
    chalearn.main(
        [
            "--lists",
            str(isogd["lists"]),
            "--keypoints",
            str(isogd["keypoints"]),
            "--out",
            str(isogd["out"]),
            "--no_progress",
            "--body",
        ]
    )
    m = json.loads((isogd["out"] / "manifest.json").read_text())
    assert len(m["classes"]) == 249 and m["classes"][9] == "10" and m["classes"][98] == "99"
    assert len(m["splits"]["train"]) == 4 and m["info"]["other_classes"]["train"] == 0
    assert m["streams"]["body"]["shape"] == [None, 25, 3]
    side = json.loads((isogd["out"] / "shard-00000.json").read_text())
    assert dict(zip(side["ids"], side["labels"]))["train/001/M_00003"] == 98


def test_list_and_class_file_errors(tmp_path):
    bad = tmp_path / "train_list.txt"
    bad.write_text("train/001/M_00001.avi train/001/K_00001.avi 10\nonly_one_field\n")
    with pytest.raises(ChaLearnError, match="train_list.txt:2: expected"):
        chalearn.read_list(bad)
    bad.write_text("train/001/M_00001.avi train/001/K_00001.avi ten\n")
    with pytest.raises(ChaLearnError, match="train_list.txt:1: label 'ten'"):
        chalearn.read_list(bad)
    bad.write_text("a.avi b.avi 1\na.avi b.avi 2\n")
    with pytest.raises(ChaLearnError, match="already listed on line 1"):
        chalearn.read_list(bad)
    bad.write_text("train/001/M_00001.avi train/001/K_00001.avi 250\n")
    with pytest.raises(ChaLearnError, match="outside the IsoGD ids"):
        chalearn.plan(tmp_path, tmp_path)
    cls = tmp_path / "classes.txt"
    cls.write_text("3 Land\n3 HoldOver\n")
    with pytest.raises(ChaLearnError, match="classes.txt:2: label id 3"):
        chalearn.read_classes(cls)
    cls.write_text("x Land\n")
    with pytest.raises(ChaLearnError, match="classes.txt:1: label id 'x'"):
        chalearn.read_classes(cls)
    cls.write_text("# nothing\n")
    with pytest.raises(ChaLearnError, match="no classes"):
        chalearn.read_classes(cls)
    with pytest.raises(ChaLearnError, match="none of train_list.txt"):
        chalearn.plan(tmp_path / "empty", tmp_path)


def test_unreadable_sequence_is_rejected(isogd):
    victim = sorted((isogd["keypoints"] / "train/001/M_00001").iterdir())[2]
    victim.write_text('{"people": [{"pose_keypoints_2d": [1, 2]}]}')
    m = chalearn.convert_chalearn(
        isogd["lists"], isogd["keypoints"], isogd["out"], classes=isogd["classes"], progress=False
    )
    reason = {r["id"]: r["reason"] for r in m["rejected"]}["train/001/M_00001"]
    assert victim.name in reason and "expected 75" in reason
    assert m["splits"]["train"] == ["train/001/M_00002", "train/002/M_00102"]
