"""NTU RGB+D: the .skeleton reader on real files, exactness, malformed files, body selection, splits, CLI, resume."""

import dataclasses
import json
import os
import random
import shutil
from fractions import Fraction

import numpy as np
import pytest

from conftest import DATA
from data_prep import ntu
from jaxgest.data import pipeline as data
from jaxgest.data import reader, shards
from jaxgest.data.shards import RejectSample

NTU = DATA / "ntu"
ONE = NTU / "S001C001P001R001A011.skeleton"  # 82 frames, 1 body
TWO = NTU / "S001C003P008R002A058.skeleton"  # 70 frames, 2 bodies
FIELDS = 12
NUM_JOINTS = 25


def reference_read(text: str) -> tuple[int, list[tuple[int, str, list[str]]]]:
    """Independent plain reader: (frame count, [(frame, body ID, 300 value tokens)])."""
    lines = [ln.split() for ln in text.splitlines() if ln.strip()]
    pos, occ = 1, []
    for t in range(int(lines[0][0])):
        nb = int(lines[pos][0])
        pos += 1
        for _ in range(nb):
            body_id = lines[pos][0]
            nj = int(lines[pos + 1][0])
            toks = [tok for row in lines[pos + 2 : pos + 2 + nj] for tok in row]
            occ.append((t, body_id, toks))
            pos += 2 + nj
    return int(lines[0][0]), occ


def head(path, frames: int, newline: str = "\r\n") -> str:
    """The first ``frames`` frames of a real file, header adjusted, with the given line ending."""
    lines = path.read_text().splitlines()
    out, pos = [str(frames)], 1
    for _ in range(frames):
        nb = int(lines[pos])
        out.append(lines[pos])
        pos += 1
        for _ in range(nb):
            out += lines[pos : pos + 27]
            pos += 27
    return newline.join(out) + newline


def parse(text: str, name: str = "t.skeleton") -> ntu.Skeleton:
    return ntu.parse_skeleton(text.encode(), source=name)


def assert_same(a: ntu.Skeleton, b: ntu.Skeleton) -> None:
    assert a.body_ids == b.body_ids
    for k in ("xyz", "depth_xy", "color_xy", "orientation", "tracking", "present"):
        x, y = getattr(a, k), getattr(b, k)
        assert x.dtype == y.dtype and x.shape == y.shape, k
        assert np.array_equal(x.view(np.uint8), y.view(np.uint8)), k  # bit for bit (signed zeros too)


def fast(raw: bytes, source: str = "t") -> ntu.Skeleton | None:
    """The compiled scanner's result (None: it leaves the file to the strict parser)."""
    if ntu._scanner() is None:
        pytest.skip("numba is not installed")
    buf = np.full(len(raw) + ntu._PAD, 32, np.uint8)
    buf[: len(raw)] = np.frombuffer(raw, np.uint8)
    return ntu._parse_fast(buf, len(raw), source)


def stacked(s: ntu.Skeleton) -> np.ndarray:
    """(T, M, 25, 12) in file column order."""
    return np.concatenate([s.xyz, s.depth_xy, s.color_xy, s.orientation, s.tracking[..., None].astype(np.float32)], -1)


# --------------------------------------------------------------------------- reader on the real files


def test_reader_one_body_file():
    s = ntu.read_skeleton(ONE)
    assert (s.num_frames, s.num_bodies) == (82, 1)
    assert s.body_ids == ["72057594037931648"]
    assert s.xyz.shape == (82, 1, 25, 3) and s.xyz.dtype == np.float32
    assert s.depth_xy.shape == s.color_xy.shape == (82, 1, 25, 2)
    assert s.orientation.shape == (82, 1, 25, 4) and s.tracking.shape == (82, 1, 25) and s.tracking.dtype == np.int8
    assert s.present.all()
    # first joint of the first frame, line 5: "0.2058097 0.1920515 3.810989 276.0976 190.0662 1032.328 514.0889
    #                                  -0.1705678 0.04232755 0.9718983 -0.1566168 2"
    f32 = lambda *v: np.array(v, np.float32)  # noqa: E731
    np.testing.assert_array_equal(s.xyz[0, 0, 0], f32(0.2058097, 0.1920515, 3.810989))
    np.testing.assert_array_equal(s.depth_xy[0, 0, 0], f32(276.0976, 190.0662))
    np.testing.assert_array_equal(s.color_xy[0, 0, 0], f32(1032.328, 514.0889))
    np.testing.assert_array_equal(s.orientation[0, 0, 0], f32(-0.1705678, 0.04232755, 0.9718983, -0.1566168))
    assert s.tracking[0, 0, 0] == 2


def test_reader_two_body_file():
    s = ntu.read_skeleton(TWO)
    assert (s.num_frames, s.num_bodies) == (70, 2)
    assert s.body_ids == ["72057594037944738", "72057594037944734"]  # first-seen order, exact 64-bit IDs
    assert s.present.all()
    np.testing.assert_array_equal(s.xyz[0, 0, 0], np.array([0.7201789, 0.1647426, 3.561895], np.float32))
    np.testing.assert_array_equal(s.color_xy[0, 1, 0], np.array([834.7666, 559.0992], np.float32))
    assert int(s.body_ids[0]) == 72057594037944738  # a float64 would have rounded it to ...944736


@pytest.mark.parametrize("path", [ONE, TWO], ids=["one_body", "two_bodies"])
def test_every_value_is_the_decimal_text_as_float32(path):
    text = path.read_text()
    s = ntu.read_skeleton(path)
    frames, occ = reference_read(text)
    assert frames == s.num_frames and len(occ) == int(s.present.sum())
    got = stacked(s)
    slot = {b: i for i, b in enumerate(s.body_ids)}
    for t, body_id, toks in occ:
        want = np.array([np.float32(float(tok)) for tok in toks], np.float32).reshape(25, FIELDS)
        assert np.array_equal(got[t, slot[body_id]].view(np.uint32), want.view(np.uint32)), (t, body_id)
    # and within 1 ulp of the exact decimal (so of the correctly rounded float32), on a sample
    rng = random.Random(0)
    for t, body_id, toks in rng.sample(occ, 5):
        values = got[t, slot[body_id]].reshape(-1)
        for k in rng.sample(range(len(toks)), 40):
            v, exact = values[k], Fraction(toks[k])
            below, above = np.nextafter(v, np.float32(-np.inf)), np.nextafter(v, np.float32(np.inf))
            assert Fraction(float(below)) <= exact <= Fraction(float(above)), (toks[k], v)


def test_fast_path_handles_the_real_files_and_agrees_with_the_strict_parser():
    for path in (ONE, TWO):
        raw = path.read_bytes()
        got = fast(raw, str(path))
        assert got is not None  # the real files take the compiled path
        assert_same(got, ntu._parse_lines(raw, str(path)))


def test_crlf_lf_mixed_and_no_final_newline_read_the_same():
    crlf = parse(head(TWO, 6, "\r\n"))
    assert crlf.xyz.shape == (6, 2, 25, 3)
    assert_same(parse(head(TWO, 6, "\n")), crlf)
    lines = head(TWO, 6, "\n").split("\n")
    mixed = "".join(ln + ("\r\n" if i % 3 else "\n") for i, ln in enumerate(lines[:-1]))
    assert_same(parse(mixed), crlf)
    assert_same(parse(head(TWO, 6, "\r\n").rstrip()), crlf)
    # extra blank lines and trailing spaces are tolerated (by the strict parser)
    assert_same(parse(head(TWO, 6, " \r\n\r\n")), crlf)


def _number_formats(x: float) -> list[str]:
    return [repr(x), f"{x:.7g}", f"{x:.9g}", f"{x:E}", f"{x:.3e}", f"{x:.10f}", f"{x:.15f}", f"{x:.16g}"]


def test_fast_path_is_exact_on_unusual_numbers():
    """Exponents, long digit strings, signs, leading zeros: same bits as float32(float(token))."""
    rng = np.random.default_rng(0)
    pool = [
        "0",
        "-0",
        "00012",
        "-0.0",
        "5.",
        ".5",
        "-.25",
        "+1.5",
        "1e3",
        "-7.257856E-05",
        "1234567.891",
        "0.000000000123456789",
        "99999999999999.9",
        "123456789012345",
        "1234567890123456789",
        "3.4028234e38",
        "1e-45",
        "2",
        "-1",
    ]
    for _ in range(60):
        x = float(rng.standard_normal() * 10.0 ** rng.integers(-8, 6))
        pool += _number_formats(x)
    rng.shuffle(pool)
    text = head(ONE, 3)
    lines = text.split("\r\n")
    k = 0
    for i, ln in enumerate(lines):
        toks = ln.split()
        if len(toks) == FIELDS:
            for j in range(FIELDS - 1):  # keep the trackingState column valid
                toks[j] = pool[k % len(pool)]
                k += 1
            lines[i] = " ".join(toks)
    text = "\r\n".join(lines)
    raw = text.encode()
    got = fast(raw)
    assert got is not None
    strict = ntu._parse_lines(raw, "t")
    assert_same(got, strict)
    _, occ = reference_read(text)
    got = stacked(got)
    for t, _, toks in occ:
        want = np.array([np.float32(float(tok)) for tok in toks], np.float32).reshape(25, FIELDS)
        assert np.array_equal(got[t, 0].view(np.uint32), want.view(np.uint32))


def test_random_edits_never_give_the_fast_path_a_different_answer():
    rng = random.Random(1)
    base = head(TWO, 2, "\n")
    for _ in range(150):
        chars = list(base)
        for _ in range(rng.randint(1, 3)):
            i = rng.randrange(len(chars))
            chars[i] = rng.choice("0123456789.-+eE x\t\n\r")
        raw = "".join(chars).encode()
        try:
            strict = ntu._parse_lines(raw, "t")
        except ntu.SkeletonFormatError as e:
            try:
                got = fast(raw)
            except ntu.SkeletonFormatError as e2:
                assert str(e2) == str(e)  # e.g. a value beyond float32: both report it alike
                continue
            assert got is None, "the fast path accepted a file the strict parser rejects"
            continue
        got = fast(raw)
        if got is not None:
            assert_same(got, strict)


def _random_number(rng: random.Random) -> str:
    """A decimal in one of the spellings a writer might use (Kinect's C# ToString, printf, repr, ...)."""
    x = rng.choice([-1, 1]) * rng.random() * 10.0 ** rng.randint(-9, 5)
    kind = rng.randrange(12)
    if kind == 0:
        return rng.choice(["0", "-0", "-0.0", "0.0", "2", "-1", "5.", ".5", "-.25", "+1.5", "007", "1e3"])
    if kind == 1:
        return str(rng.randint(-2000, 2000))  # integers without a dot
    if kind == 2:
        return f"{x:E}" if rng.random() < 0.5 else f"{x:.{rng.randint(0, 8)}e}"
    if kind == 3:
        return repr(x)  # up to 17 significant digits: some left to float()
    if kind == 4:
        return f"{x:.{rng.randint(9, 16)}f}"  # many decimals
    return f"{x:.{rng.randint(0, 8)}f}" if kind < 8 else f"{x:.7g}"  # the usual NTU spellings


def _random_file(rng: random.Random) -> bytes:
    """A valid .skeleton text: random frame / body counts and IDs, CRLF or LF, odd spacing now and then."""
    newline = rng.choice(["\r\n", "\n"])
    ids = [str(rng.randrange(10**15, 10**18)) for _ in range(4)]
    num_frames = rng.randint(0, 5)
    lines = [str(num_frames)]
    for _ in range(num_frames):
        bodies = rng.sample(ids, rng.randint(0, 3))
        lines.append(str(len(bodies)))
        for bid in bodies:
            lines.append(" ".join([bid] + [_random_number(rng) for _ in range(8)] + [str(rng.randint(0, 2))]))
            lines.append("25")
            for _ in range(NUM_JOINTS):
                toks = [_random_number(rng) for _ in range(FIELDS - 1)] + [rng.choice(["0", "1", "2", "2.0", "-0"])]
                lines.append(" ".join(toks))
    if rng.random() < 0.3:  # spacing the strict parser accepts too: tabs, double spaces, blank lines
        i = rng.randrange(len(lines))
        lines[i] = rng.choice(["  ", "\t", " \x0b"]).join(lines[i].split(" ")) + rng.choice(["", " ", "\t"])
        lines.insert(rng.randrange(len(lines) + 1), rng.choice(["", "  ", "\t"]))
    return (newline.join(lines) + (newline if rng.random() < 0.8 else "")).encode()


def test_compiled_scanner_equals_the_strict_parser_on_random_files():
    rng = random.Random(3)
    for i in range(60):
        raw = _random_file(rng)
        got = fast(raw)
        assert got is not None, (i, raw[:200])  # every file here is valid: the scanner takes them all
        assert_same(got, ntu._parse_lines(raw, "t"))
    # and on the real files with every token re-spelled at random (same values, other text)
    lines = head(TWO, 4, "\n").split("\n")
    for _ in range(3):
        out = []
        for ln in lines:
            toks = ln.split()
            if len(toks) == FIELDS:
                toks = [rng.choice([t, repr(float(t)), f"{float(t):E}", f"{float(t):.12f}"]) for t in toks[:-1]] + toks[
                    -1:
                ]
            out.append(" ".join(toks))
        raw = "\r\n".join(out).encode()
        assert_same(fast(raw), ntu._parse_lines(raw, "t"))


def test_signed_zeros_and_integers_keep_their_bits():
    lines = _lines(ONE, 1)
    toks = lines[4].split()
    toks[:6] = ["-0", "-0.0", "0", "12", "-7", "+0.5"]
    lines[4] = " ".join(toks)
    s = fast("\r\n".join(lines).encode())
    want = np.array([-0.0, -0.0, 0.0, 12.0, -7.0, 0.5], np.float32)
    assert np.array_equal(stacked(s)[0, 0, 0, :6].view(np.uint32), want.view(np.uint32))


# --------------------------------------------------------------------------- malformed files


def _lines(path=ONE, frames=3):
    return head(path, frames).split("\r\n")


def _error(text: str) -> ntu.SkeletonFormatError:
    with pytest.raises(ntu.SkeletonFormatError) as e:
        parse(text, "/data/S001C001P001R001A011.skeleton")
    assert isinstance(e.value, ValueError)
    assert "/data/S001C001P001R001A011.skeleton" in str(e.value)
    return e.value


def test_malformed_truncated():
    lines = _lines()
    e = _error("\r\n".join(lines[:40]))  # frame 2 stops after 10 of its 25 joint rows
    assert e.frame == "2/3" and "unexpected end of file" in str(e) and "frame 2/3" in str(e)


def test_malformed_wrong_field_count():
    lines = _lines()
    lines[10] = " ".join(lines[10].split()[:11])  # frame 1, joint 7: 11 of 12 fields
    e = _error("\r\n".join(lines))
    assert e.line == 11 and e.frame == "1/3" and "has 11 fields, expected 12" in str(e)
    lines = _lines()
    lines[2] = " ".join(lines[2].split()[:9])  # a body info line with 9 of 10 fields
    e = _error("\r\n".join(lines))
    assert e.line == 3 and "info line has 9 fields, expected 10" in str(e)


def test_malformed_counts_that_keep_the_token_total():
    lines = _lines()
    info = lines[2].split()
    lines[2] = " ".join(info[:9])  # the info line loses its last field to the joint count line:
    lines[3] = f"{info[9]} 25"  # the same tokens in the same order, only the line break moved
    raw = "\r\n".join(lines).encode()
    assert fast(raw) is None
    e = _error("\r\n".join(lines))
    assert e.line == 3 and "info line has 9 fields, expected 10" in str(e)
    lines = _lines()
    lines[3] = "25 0"  # the joint count line with two fields, the next row with one less
    lines[4] = " ".join(lines[4].split()[1:])
    assert "joint count line has 2 fields, expected 1" in str(_error("\r\n".join(lines)))


def test_malformed_non_numeric():
    lines = _lines()
    toks = lines[33].split()  # frame 2 (lines 30..57), joint 2
    toks[2] = "abc"
    lines[33] = " ".join(toks)
    e = _error("\r\n".join(lines))
    assert e.line == 34 and e.frame == "2/3" and "field 3 (z) is not a number: 'abc'" in str(e)
    for bad in ("1.2.3", "nan", "inf", "1-2", "--1", "0x1F", "1_000"):
        lines = _lines()
        toks = lines[5].split()
        toks[0] = bad
        lines[5] = " ".join(toks)
        assert "is not a number" in str(_error("\r\n".join(lines))), bad
    lines = _lines()
    lines[2] = "7.2057594037931648e16" + lines[2][len("72057594037931648") :]
    assert "bodyID '7.2057594037931648e16' is not an integer" in str(_error("\r\n".join(lines)))


def test_malformed_joint_count_not_25():
    lines = _lines()
    lines[3] = "24"
    del lines[4]
    e = _error("\r\n".join(lines))
    assert e.line == 4 and "joint count 24, expected 25" in str(e)


def test_malformed_header_frame_count_not_matching():
    lines = _lines()
    lines[0] = "4"  # the file holds 3 frames
    e = _error("\r\n".join(lines))
    assert e.frame == "4/4" and "header frame count is wrong" in str(e)
    lines[0] = "2"
    e = _error("\r\n".join(lines))
    assert e.line == 58 and "after the 2 frames announced in the header" in str(e)
    lines[0] = "three"
    assert "header frame count 'three' is not a non-negative integer" in str(_error("\r\n".join(lines)))


def test_malformed_other():
    assert "file is empty" in str(_error(""))
    assert "file is empty" in str(_error(" \r\n\r\n"))
    lines = _lines()
    lines[1] = "1.5"
    assert "body count '1.5' is not a non-negative integer" in str(_error("\r\n".join(lines)))
    lines = _lines()
    toks = lines[5].split()
    toks[11] = "3"
    lines[5] = " ".join(toks)
    assert "trackingState 3 is not 0, 1 or 2" in str(_error("\r\n".join(lines)))
    lines = _lines(TWO)
    lines[29] = lines[2]  # frame 1 lists the first body twice
    assert "appears twice in the frame" in str(_error("\r\n".join(lines)))
    with pytest.raises(ntu.SkeletonFormatError, match="not ASCII"):
        ntu.parse_skeleton(head(ONE, 1).encode().replace(b"0.2058097", b"0.20\xc3\xa9"), "t")


def test_frames_without_bodies_and_absent_bodies_are_zero():
    one = _lines(ONE, 3)
    # frame 2 has no body; frame 3 has a second body seen only there
    body = one[2:29]
    second = [body[0].replace("72057594037931648", "72057594037931649")] + body[1:]
    text = "\r\n".join(["3", "1", *body, "0", "2", *body, *second]) + "\r\n"
    s = parse(text)
    assert s.body_ids == ["72057594037931648", "72057594037931649"]
    assert s.present.tolist() == [[True, False], [False, False], [True, True]]
    assert not s.xyz[1].any() and not s.xyz[0, 1].any() and not s.tracking[0, 1].any()
    np.testing.assert_array_equal(s.xyz[2, 1], s.xyz[0, 0])
    assert parse("0\r\n").xyz.shape == (0, 0, 25, 3)


# --------------------------------------------------------------------------- samples, bodies, denoising


def test_body_selection_on_the_two_body_file():
    s = ntu.read_skeleton(TWO)
    # independent motion energy: per joint and coordinate, the variance over the frames, summed
    energy = [float(np.var(s.xyz[:, m].astype(np.float64), axis=0).sum()) for m in range(2)]
    np.testing.assert_allclose(ntu.body_energy(s), energy, rtol=1e-9)
    order = sorted(range(2), key=lambda m: -energy[m])
    sample = ntu.skeleton_to_sample(s, TWO.stem)
    assert sample.id == TWO.stem and sample.label == 57
    assert sample.meta["body_ids"] == " ".join(s.body_ids[m] for m in order)
    for slot, m in enumerate(order):
        np.testing.assert_array_equal(sample.streams["x3d"][:, slot], s.xyz[:, m])
        np.testing.assert_array_equal(sample.streams["x2d"][:, slot], s.color_xy[:, m])
        np.testing.assert_array_equal(sample.streams["tracking"][:, slot], s.tracking[:, m])
    assert sample.streams["x3d"].shape == (70, 2, 25, 3) and sample.streams["tracking"].dtype == np.int8
    meta = {k: sample.meta[k] for k in ("setup", "camera", "subject", "replication", "action")}
    assert meta == {"setup": 1, "camera": 3, "subject": 8, "replication": 2, "action": 58}


def test_a_recording_whose_bodies_are_all_zero_is_rejected():
    s = ntu.read_skeleton(ONE)
    zero = dataclasses.replace(s, xyz=np.zeros_like(s.xyz), color_xy=np.zeros_like(s.color_xy))
    with pytest.raises(RejectSample, match="every joint of its 1 body is zero in every frame: nobody detected"):
        ntu.skeleton_to_sample(zero, ONE.stem)
    assert ntu.skeleton_to_sample(s, ONE.stem).streams["x3d"].any()


def _three_body_text() -> str:
    """The two-body file's first 20 frames plus a static third body in frames 3..7 (a short spurious one)."""
    lines = _lines(TWO, 20)
    out, pos = ["20"], 1
    third = None
    for t in range(20):
        nb = int(lines[pos])
        bodies = [lines[pos + 1 + 27 * b : pos + 1 + 27 * (b + 1)] for b in range(nb)]
        pos += 1 + 27 * nb
        if third is None:
            third = [bodies[0][0].replace("72057594037944738", "72057594037944999"), *bodies[0][1:]]
        if 3 <= t < 8:
            bodies.append(third)
        out.append(str(len(bodies)))
        out += [ln for b in bodies for ln in b]
    return "\r\n".join(out) + "\r\n"


def test_more_than_two_bodies_keep_the_two_most_active_and_denoise_records_removals():
    s = parse(_three_body_text())
    assert s.body_ids == ["72057594037944738", "72057594037944734", "72057594037944999"]
    assert s.present[:, 2].sum() == 5
    plain = ntu.skeleton_to_sample(s, "S001C003P008R002A058")
    assert "72057594037944999" not in plain.meta["body_ids"]  # static: zero motion, ranked last
    assert plain.meta["bodies"] == 3 and plain.meta["num_removed"] == 0 and plain.meta["removed"] == ""
    den = ntu.skeleton_to_sample(s, "S001C003P008R002A058", denoise=True)
    assert den.meta["num_removed"] == 1
    assert den.meta["removed"] == "72057594037944999 length 5 <= 11 frames"
    np.testing.assert_array_equal(den.streams["x3d"], plain.streams["x3d"])


def test_denoise_spread_rule_and_never_empties():
    s = parse(_three_body_text())
    wide = ntu.Skeleton(s.body_ids, s.xyz.copy(), s.depth_xy, s.color_xy, s.orientation, s.tracking, s.present)
    wide.xyz[:, 1, :, 0] *= 50.0  # body 2 becomes far wider than tall in every frame
    kept, removed, _ = ntu.denoise_bodies(wide)
    assert kept == [0] and [r[0] for r in removed] == ["72057594037944999", "72057594037944734"]
    assert "spread: 100% of frames wider than tall" in removed[1][1]
    short = parse(head(ONE, 5))  # the only body is short: it is kept
    kept, removed, _ = ntu.denoise_bodies(short)
    assert kept == [0] and removed == []


def test_names_and_split_membership():
    n = ntu.NtuName.parse("S017C002P040R002A060")
    assert (n.setup, n.camera, n.subject, n.replication, n.action) == (17, 2, 40, 2, 60)
    for bad in ("S01C002P040R002A060", "S017C002P040R002A060x", "s017c002p040r002a060"):
        with pytest.raises(ntu.NtuNameError):
            ntu.NtuName.parse(bad)
    recs = [
        dict(id=name, **ntu.NtuName.parse(name).as_meta())
        for name in ("S001C001P001R001A001", "S001C002P003R001A001", "S001C003P038R002A060", "S002C001P040R001A010")
    ]
    sp = ntu.ntu_splits(recs)
    assert sp["xsub_train"] == ["S001C001P001R001A001", "S001C003P038R002A060"]
    assert sp["xsub_test"] == ["S001C002P003R001A001", "S002C001P040R001A010"]
    assert sp["xview_train"] == ["S001C002P003R001A001", "S001C003P038R002A060"]
    assert sp["xview_test"] == ["S001C001P001R001A001", "S002C001P040R001A010"]
    assert sorted(ntu.XSUB_TRAIN_SUBJECTS) == [1, 2, 4, 5, 8, 9, 13, 14, 15, 16, 17, 18, 19, 25, 27, 28, 31, 34, 35, 38]
    recs120 = recs + [dict(id="S018C001P045R001A061", **ntu.NtuName.parse("S018C001P045R001A061").as_meta())]
    sp = ntu.ntu_splits(recs120, num_classes=120)
    assert "S018C001P045R001A061" not in sp["xsub_train"] + sp["xsub_test"]  # not an NTU-60 sample
    assert "S018C001P045R001A061" in sp["xsub120_train"] and "S018C001P045R001A061" in sp["xset_train"]
    assert len(ntu.NTU60_CLASSES) == 60 and len(ntu.NTU120_CLASSES) == 120
    assert ntu.NTU60_CLASSES[0] == "drink water" and ntu.NTU60_CLASSES[57] == "handshaking"


def test_bundled_missing_lists_equal_the_official_files():
    official60 = ntu.read_missing_list(NTU / "NTU_RGBD_samples_with_missing_skeletons.txt")
    official120 = ntu.read_missing_list(NTU / "NTU_RGBD120_samples_with_missing_skeletons.txt")
    assert len(official60) == 302 and len(official120) == 535
    assert ntu.MISSING_SKELETONS_60 == official60 and ntu.MISSING_SKELETONS_120 == official120


# --------------------------------------------------------------------------- the CLI


def _src(tmp_path):
    """The two real files, two good renamed copies, and broken / excluded ones."""
    src = tmp_path / "src"
    (src / "sub").mkdir(parents=True)
    shutil.copy(ONE, src)
    shutil.copy(TWO, src / "sub")
    shutil.copy(ONE, src / "S002C002P003R001A011.skeleton")
    shutil.copy(TWO, src / "S002C001P004R002A058.skeleton")
    raw = ONE.read_bytes()
    (src / "S003C001P005R001A001.skeleton").write_bytes(raw[: len(raw) // 3])  # truncated
    (src / "S003C001P006R001A002.skeleton").write_bytes(raw.replace(b"3.810989", b"3.8x0989", 1))
    shutil.copy(ONE, src / "S001C002P005R002A008.skeleton")  # on the official missing list
    shutil.copy(ONE, src / "S018C001P045R001A061.skeleton")  # NTU-120
    shutil.copy(ONE, src / "notes.skeleton")  # not an NTU name
    return src


def test_cli_end_to_end(tmp_path, capsys):
    src, out = _src(tmp_path), tmp_path / "out"
    assert ntu.main(["--src", str(src), "--out", str(out), "--shard_size", "2", "--no_progress"]) == 0
    assert "4 samples" in capsys.readouterr().out
    ds = reader.open_dataset(out)
    good = ["S001C001P001R001A011", "S001C003P008R002A058", "S002C001P004R002A058", "S002C002P003R001A011"]
    assert sorted(ds.ids.tolist()) == good
    rejected = {r["id"]: r["reason"] for r in ds.manifest["rejected"]}
    assert set(rejected) == {
        "S003C001P005R001A001",
        "S003C001P006R001A002",
        "S001C002P005R002A008",
        "S018C001P045R001A061",
        "notes",
    }  # nothing else lost
    assert "truncated" in rejected["S003C001P005R001A001"]
    assert "is not a number: '3.8x0989'" in rejected["S003C001P006R001A002"]
    assert "frame 1/82, line 5" in rejected["S003C001P006R001A002"]
    assert "missing skeletons" in rejected["S001C002P005R002A008"]
    assert "--classes 120" in rejected["S018C001P045R001A061"]
    assert "not an NTU sample name" in rejected["notes"]
    m = ds.manifest
    assert m["classes"] == list(ntu.NTU60_CLASSES) and m["name"] == "ntu60"
    assert m["streams"]["x3d"]["shape"] == [None, 2, 25, 3] and m["streams"]["tracking"]["dtype"] == "int8"
    assert m["splits"]["xview_test"] == ["S001C001P001R001A011", "S002C001P004R002A058"]
    assert sorted(m["splits"]["xsub_test"]) == ["S002C002P003R001A011"]  # subject 3
    streams, labels, idx = data.load_split(ds, "xview_train", ["x3d"])
    assert ds.ids[idx].tolist() == ["S001C003P008R002A058", "S002C002P003R001A011"]
    assert labels.tolist() == [57, 10]
    skel = ntu.read_skeleton(TWO)
    first = ntu.rank_bodies(skel, [0, 1], ntu.body_energy(skel))[0]
    np.testing.assert_array_equal(streams["x3d"][0].reshape(70, 2, 25, 3)[:, 0], skel.xyz[:, first])
    assert ds.meta["subject"].tolist() == [1, 8, 4, 3] and ds.meta["bodies"].tolist() == [1, 2, 2, 1]

    # the same conversion with 2 worker processes gives the same samples
    out2 = tmp_path / "out2"
    assert ntu.main(["--src", str(src), "--out", str(out2), "--workers", "2", "--no_progress"]) == 0
    ds2 = reader.open_dataset(out2)
    assert ds2.ids.tolist() == ds.ids.tolist() and ds2.manifest["rejected"] == m["rejected"]
    for split in m["splits"]:
        a, _, _ = data.load_split(ds, split, ["x3d", "x2d", "tracking"])
        b, _, _ = data.load_split(ds2, split, ["x3d", "x2d", "tracking"])
        for k in a:
            np.testing.assert_array_equal(a[k].values, b[k].values)

    # NTU-120 accepts the A061 file
    out3 = tmp_path / "out3"
    assert ntu.main(["--src", str(src), "--out", str(out3), "--classes", "120", "--no_progress"]) == 0
    m3 = json.loads((out3 / "manifest.json").read_text())
    assert m3["num_samples"] == 5 and len(m3["classes"]) == 120 and "xset_train" in m3["splits"]
    # --missing none keeps the listed sample
    out4 = tmp_path / "out4"
    assert ntu.main(["--src", str(src), "--out", str(out4), "--missing", "none", "--no_progress"]) == 0
    assert json.loads((out4 / "manifest.json").read_text())["num_samples"] == 5


def test_cli_errors(tmp_path, capsys):
    src = _src(tmp_path)
    assert ntu.main(["--src", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 1
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert ntu.main(["--src", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 1
    assert "holds no *.skeleton files" in capsys.readouterr().err
    (tmp_path / "afile").write_text("x")
    assert ntu.main(["--src", str(src), "--out", str(tmp_path / "afile" / "out"), "--no_progress"]) == 1
    assert "not writable" in capsys.readouterr().err
    out = tmp_path / "out"
    assert ntu.main(["--src", str(src), "--out", str(out), "--no_progress"]) == 0
    assert ntu.main(["--src", str(src), "--out", str(out), "--denoise", "--no_progress"]) == 1
    assert "different source or arguments" in capsys.readouterr().err
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(ONE, other)
    assert ntu.main(["--src", str(other), "--out", str(out), "--no_progress"]) == 1
    assert ntu.main(["--src", str(src), "--out", str(out), "--missing", str(tmp_path / "nolist")]) == 1
    dup = tmp_path / "dup"
    (dup / "a").mkdir(parents=True)
    shutil.copy(ONE, dup)
    shutil.copy(ONE, dup / "a")
    assert ntu.main(["--src", str(dup), "--out", str(tmp_path / "o5")]) == 1
    assert "duplicate sample names" in capsys.readouterr().err


def test_resume_after_an_interrupted_run(tmp_path, monkeypatch):
    src, out = _src(tmp_path), tmp_path / "out"
    real_write = shards.DatasetWriter.write_shard
    calls, armed = [], [True]

    def crash_on_second(self, index, samples, rejected):
        calls.append(index)
        if armed[0] and len(calls) == 2:
            armed[0] = False
            raise KeyboardInterrupt  # the user pressed ^C while shard 1 was being written
        return real_write(self, index, samples, rejected)

    monkeypatch.setattr(shards.DatasetWriter, "write_shard", crash_on_second)
    with pytest.raises(KeyboardInterrupt):
        ntu.convert_ntu(src, out, shard_size=1, progress=False)
    assert not (out / "manifest.json").exists() and (out / "shard-00000.npz").exists()
    first = (out / "shard-00000.npz").stat()
    calls.clear()
    manifest = ntu.convert_ntu(src, out, shard_size=1, progress=False)
    assert calls == [1, 2, 3, 4, 5]  # shard 0 was kept, the rest written
    again = (out / "shard-00000.npz").stat()
    assert (again.st_ino, again.st_mtime_ns) == (first.st_ino, first.st_mtime_ns)
    monkeypatch.setattr(shards.DatasetWriter, "write_shard", real_write)
    fresh = ntu.convert_ntu(src, tmp_path / "fresh", shard_size=1, progress=False)
    assert manifest["num_samples"] == fresh["num_samples"] == 4
    assert manifest["splits"] == fresh["splits"] and manifest["rejected"] == fresh["rejected"]
    ds, dsf = reader.open_dataset(out), reader.open_dataset(tmp_path / "fresh")
    a, _, _ = data.load_split(ds, "xsub_train", ["x3d"])
    b, _, _ = data.load_split(dsf, "xsub_train", ["x3d"])
    np.testing.assert_array_equal(a["x3d"].values, b["x3d"].values)
    assert os.listdir(out) and not [f for f in os.listdir(out) if f.endswith(".tmp")]


def test_two_workers_over_many_shards_give_the_same_dataset(tmp_path):
    src = _src(tmp_path)
    one = ntu.convert_ntu(src, tmp_path / "w1", shard_size=1, progress=False)
    two = ntu.convert_ntu(src, tmp_path / "w2", shard_size=1, workers=2, progress=False)
    assert two["splits"] == one["splits"] and two["rejected"] == one["rejected"] and len(two["shards"]) == 4
    a, b = reader.open_dataset(tmp_path / "w1"), reader.open_dataset(tmp_path / "w2")
    assert a.ids.tolist() == b.ids.tolist()
    x, _, _ = data.load_split(a, "xview_test", ["x3d", "x2d", "tracking"])
    y, _, _ = data.load_split(b, "xview_test", ["x3d", "x2d", "tracking"])
    for k in x:
        np.testing.assert_array_equal(x[k].values, y[k].values)


def test_without_numba_the_strict_parser_reads_every_file(monkeypatch):
    compiled = ntu.read_skeleton(TWO)
    monkeypatch.setattr(ntu, "_scanner", lambda: None)  # what _scanner() returns when numba is missing
    assert_same(ntu.read_skeleton(TWO), compiled)
    assert "truncated" in str(_error("\r\n".join(_lines()[:40])))
