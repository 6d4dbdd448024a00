"""The compiled fast path of the NTU ``.skeleton`` reader (numba; used by ``data_prep.ntu``).

``scan_skeleton(b, n)`` walks the file's bytes once: the header frame count, per frame a body
count, per body a 10-field info line (the body ID kept as its byte span), a joint count of 25
and 25 rows of 12 numbers, with the line structure the strict parser requires (every line
holds exactly its fields; blank lines and any ASCII whitespace are allowed where
``bytes.split`` allows them).

Numbers are exact: the digits form an integer mantissa m and the value is m / 10**k or
m * 10**k (k = decimals - exponent) in float64, one correctly rounded operation on exact
operands while m <= 2**53 and |k| <= 22 (Clinger's fast path), then cast to float32: bit
for bit ``np.float32(float(token))``. The usual joint value ``-?d{1,7}(.d{0,8})?`` is read
without per-byte loops: two unaligned 8-byte loads at the token give its end (the first
whitespace byte) and its digits (SWAR: 8 digits combined with 3 multiplies). A valid number
outside the exact range is returned as an "odd" token for the caller to convert with
``float``; anything else (a byte that is not printable ASCII or whitespace, a non-number, a
wrong field count, a joint count other than 25, a duplicate body in a frame, a
trackingState other than 0/1/2, a wrong frame count, trailing content) returns a non-zero
status, and the caller hands the file to the strict line parser, which raises the exact
error.

Compiled on first use (~13 s on one core) and cached in ``__pycache__`` beside this file
(``cache=True``; loading it takes ~0.5 s per process); where no cache directory is
writable numba compiles in memory instead.
"""

from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic

NUM_JOINTS = 25
NUM_FIELDS = 12
INFO_FIELDS = 10
MAX_ODD = 1024  # tokens left to float() per file; beyond that the strict parser reads the file
_MIN_OCC_BYTES = 600  # a body occurrence is >= 300 numbers and their separators
_P10 = np.array([float(10**k) for k in range(23)])  # exact in float64 (5**22 < 2**53)
_M_LIMIT = 10**17  # mantissa digits are accumulated while m < this (int64-safe)
_EXACT = 2**53

PAD = 16  # spaces after the file's bytes: the 8-byte word loads read up to 15 bytes past a token's start

# The dense (T, M, 25, 12) float32 grid of a file may take this many bytes, or this many times the
# file's size, whichever is more (a real NTU file: about its own size); beyond it the file is refused
# (FAIL_DENSE: T and M are returned for the message, the arrays are empty), never allocated.
DENSE_FLOOR_BYTES = 8 << 20  # = data_prep.ntu's
DENSE_PER_FILE_BYTE = 64

OK = 0
(
    FAIL_EMPTY,
    FAIL_HEADER,
    FAIL_COUNT,
    FAIL_ID,
    FAIL_NUMBER,
    FAIL_LINE,
    FAIL_JOINTS,
    FAIL_DUPLICATE,
    FAIL_TRACKING,
    FAIL_TRAILING,
    FAIL_CAPACITY,
    FAIL_BYTES,
    FAIL_DENSE,
) = range(1, 14)


def _jit(fn=None, **kw):
    if fn is None:
        return lambda f: _jit(f, **kw)
    try:
        return numba.njit(cache=True, nogil=True, **kw)(fn)
    except RuntimeError:  # "cannot cache function ...: no locator available": compile in memory
        return numba.njit(nogil=True, **kw)(fn)


_inline = _jit(inline="always")


@_inline
def _is_space(c: int) -> bool:
    return c == 32 or 9 <= c <= 13  # what bytes.split() splits on


@_jit
def _skip(b: np.ndarray, p: int, n: int) -> tuple[int, int]:
    """(position of the next token or n, number of line breaks crossed) from ``p``."""
    nl = 0
    while p < n:
        c = int(b[p])
        if c == 10:
            nl += 1
        elif not (c == 32 or 9 <= c <= 13):
            break
        p += 1
    return p, nl


@_jit
def _uint(b: np.ndarray, p: int, n: int) -> tuple[int, int, bool]:
    """(end, value, ok) of a token of ASCII digits only (``bytes.isdigit``) of at most 18 digits."""
    v = 0
    q = p
    while q < n:
        d = int(b[q]) - 48
        if d < 0 or d > 9:
            break
        v = v * 10 + d if q - p < 18 else v
        q += 1
    ok = p < q <= p + 18 and (q == n or _is_space(int(b[q])))
    return q, v, ok


@_jit
def _number(b: np.ndarray, p: int, n: int) -> tuple[int, float, int]:
    """(end, value, kind) of the token at ``p``; kind 0 exact here, 1 a valid number for float(), 2 not a number.

    Valid is ``[-+]?(\\d+\\.?\\d*|\\.\\d+)([eE][-+]?\\d+)?`` (the strict parser's grammar).
    """
    q = p
    if q >= n:
        return q, 0.0, 2
    c = int(b[q])
    neg = c == 45
    if c == 45 or c == 43:
        q += 1
    m = 0
    dec = 0
    big = False
    s = q
    while q < n:
        d = int(b[q]) - 48
        if d < 0 or d > 9:
            break
        if m < _M_LIMIT:
            m = m * 10 + d
        else:
            big = True
        q += 1
    digits = q - s
    if q < n and b[q] == 46:
        q += 1
        s = q
        while q < n:
            d = int(b[q]) - 48
            if d < 0 or d > 9:
                break
            if m < _M_LIMIT:
                m = m * 10 + d
                dec += 1
            else:
                big = True
            q += 1
        digits += q - s
    if digits == 0:
        return q, 0.0, 2
    e = 0
    if q < n and (int(b[q]) | 32) == 101:  # e or E
        q += 1
        eneg = False
        if q < n and (b[q] == 45 or b[q] == 43):
            eneg = b[q] == 45
            q += 1
        s = q
        while q < n:
            d = int(b[q]) - 48
            if d < 0 or d > 9:
                break
            if e < 100000:
                e = e * 10 + d
            q += 1
        if q == s:
            return q, 0.0, 2
        if eneg:
            e = -e
    if q < n and not _is_space(int(b[q])):
        return q, 0.0, 2
    if big or m > _EXACT:
        return q, 0.0, 1
    k = dec - e
    if 0 <= k <= 22:
        v = m / _P10[k]
    elif -22 <= k < 0:
        v = m * _P10[-k]
    else:
        return q, 0.0, 1
    return q, -v if neg else v, 0


@intrinsic
def _word(typingctx, arr, idx):  # noqa: ANN001, ANN202
    """The little-endian uint64 at byte ``idx`` of a uint8 array: one unaligned load (no index arithmetic)."""

    def codegen(context, builder, signature, args):  # noqa: ANN001, ANN202
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        ptr = builder.bitcast(builder.gep(ary.data, [args[1]]), ir.IntType(64).as_pointer())
        return builder.load(ptr, align=1)

    return types.uint64(arr, idx), codegen


@intrinsic
def _byte(typingctx, arr, idx):  # noqa: ANN001, ANN202
    """``arr[idx]`` for an index known to be in range (no negative-index wraparound code)."""

    def codegen(context, builder, signature, args):  # noqa: ANN001, ANN202
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        return builder.load(builder.gep(ary.data, [args[1]]))

    return types.uint8(arr, idx), codegen


# SWAR over unaligned 8-byte words (little-endian: the token's first byte is the lowest):
# per byte the high bit of NONDIGIT(w) says "not 0-9" (every byte is < 0x80: checked first).
_U = np.uint64
_ZEROS = _U(0x3030303030303030)
_HIGH = _U(0x8080808080808080)
_GE30 = _U(0x5050505050505050)  # + (0x80 - 0x30): high bit iff byte >= '0'
_GE3A = _U(0x4646464646464646)  # + (0x80 - 0x3A): high bit iff byte > '9'
_GE21 = _U(0x5F5F5F5F5F5F5F5F)  # + (0x80 - 0x21): high bit iff byte > ' ' (not whitespace)
_BYTE_INDEX = _U(0x0001020304050607)  # (1 << 8i) * this has i in its top byte
_M8 = (_U(0x00FF00FF00FF00FF), _U(0x0000FFFF0000FFFF), _U(0x00000000FFFFFFFF))
# k digits in the low k bytes -> moved to the top, '0' below: (w << SHIFT[k]) & KEEP[k] | FILL[k]
_SHIFT = np.array([0] + [8 * (8 - k) for k in range(1, 9)], np.uint64)
_KEEP = np.array([0] + [2**64 - 1] * 8, np.uint64)
_FILL = np.array([0x3030303030303030 >> (8 * k) for k in range(9)], np.uint64)
_P10I = np.array([10**k for k in range(9)], np.uint64)


@_inline
def _nondigit(w):  # noqa: ANN001, ANN202
    """The high bit of each byte of w that is not 0-9."""
    return _HIGH ^ ((w + _GE30) & _HIGH & ~((w + _GE3A) & _HIGH))


@_inline
def _first_high(x):  # noqa: ANN001, ANN202
    """Byte index (0-7) of the first byte of x with its high bit set, 8 if none."""
    low = x & (~x + _U(1))
    i = np.int64(((low >> _U(7)) * _BYTE_INDEX) >> _U(56))
    return np.int64(8) if x == 0 else i


@_inline
def _digits8(w, k):  # noqa: ANN001, ANN202
    """The value of the k (0-8) ASCII digits in the low bytes of w."""
    v = ((w << _SHIFT[k]) & _KEEP[k]) | _FILL[k]
    v -= _ZEROS
    v = (v * _U(10) + (v >> _U(8))) & _M8[0]
    v = (v * _U(100) + (v >> _U(16))) & _M8[1]
    v = (v * _U(10000) + (v >> _U(32))) & _M8[2]
    return v


@_jit
def _walk(b, n, vals, occ_t, occ_m, id_span, odd):  # noqa: ANN001, ANN202
    """Fill the per-occurrence buffers; returns (status, T, occurrences, distinct bodies, odd tokens)."""
    cap = vals.shape[0]
    bad = False
    for i in range(n):  # only ASCII text with whitespace from bytes.split's set (the SWAR code relies on it)
        c = b[i]
        bad |= (c < 9) | ((c > 13) & (c < 32)) | (c > 126)  # no early exit: vectorised
    if bad:
        return FAIL_BYTES, 0, 0, 0, 0
    p, nl = _skip(b, 0, n)
    if p == n:
        return FAIL_EMPTY, 0, 0, 0, 0
    q, T, ok = _uint(b, p, n)
    if not ok:
        return FAIL_HEADER, 0, 0, 0, 0
    p, nl = _skip(b, q, n)
    if nl == 0 and p < n:
        return FAIL_LINE, T, 0, 0, 0
    last_seen = np.full(cap, -1, np.int64)  # the frame in which each distinct body was last listed
    O = 0
    M = 0
    K = 0
    for t in range(T):
        q, nb, ok = _uint(b, p, n)
        if not ok:
            return FAIL_COUNT, T, O, M, K
        p, nl = _skip(b, q, n)
        if nl == 0 and p < n:
            return FAIL_LINE, T, O, M, K
        for _ in range(nb):
            # info line: body ID (digits, kept as bytes), 9 numbers
            s = p
            while p < n and 48 <= b[p] <= 57:
                p += 1
            if p == s or (p < n and not _is_space(int(b[p]))):
                return FAIL_ID, T, O, M, K
            e = p
            for _ in range(INFO_FIELDS - 1):
                p, nl = _skip(b, p, n)
                if nl != 0 or p == n:
                    return FAIL_LINE, T, O, M, K
                p, v, kind = _number(b, p, n)
                if kind == 2:
                    return FAIL_NUMBER, T, O, M, K
            p, nl = _skip(b, p, n)
            if nl == 0 and p < n:
                return FAIL_LINE, T, O, M, K
            q, joints, ok = _uint(b, p, n)
            if not ok or joints != NUM_JOINTS:
                return FAIL_JOINTS, T, O, M, K
            p, nl = _skip(b, q, n)
            if nl == 0 and p < n:
                return FAIL_LINE, T, O, M, K
            slot = -1
            for i in range(M):
                s0 = id_span[i, 0]
                if id_span[i, 1] - s0 == e - s:
                    same = True
                    for x in range(e - s):
                        if b[s0 + x] != b[s + x]:
                            same = False
                            break
                    if same:
                        slot = i
                        break
            if slot < 0:
                if M == cap:
                    return FAIL_CAPACITY, T, O, M, K
                id_span[M, 0] = s
                id_span[M, 1] = e
                slot = M
                M += 1
            if last_seen[slot] == t:
                return FAIL_DUPLICATE, T, O, M, K
            last_seen[slot] = t
            if O == cap:
                return FAIL_CAPACITY, T, O, M, K
            occ_t[O] = t
            occ_m[O] = slot
            for j in range(NUM_JOINTS):
                for k in range(NUM_FIELDS):
                    # The usual token -?d{1,7}(.d{0,8})? from unaligned word loads, without
                    # data-dependent branches. The next token's start depends only on the
                    # first whitespace byte in the 16 bytes from p (a short dependency chain);
                    # the digits are read beside it. Anything else goes through _number.
                    w0 = _word(b, p)
                    w1 = _word(b, p + 8)
                    l0 = _first_high(_HIGH ^ ((w0 + _GE21) & _HIGH))  # first byte <= 0x20
                    l1 = _first_high(_HIGH ^ ((w1 + _GE21) & _HIGH))
                    end = p + (l0 if l0 < 8 else 8 + l1)  # p + 16: no whitespace in 16 bytes
                    neg = (w0 & _U(0xFF)) == _U(45)
                    q = p + np.int64(neg)
                    wi = _word(b, q)
                    i = _first_high(_nondigit(wi))
                    dot = _byte(b, q + i) == 46
                    wf = _word(b, q + i + 1)
                    f = _first_high(_nondigit(wf)) if dot else np.int64(0)
                    mant = _digits8(wi, i) * _P10I[f] + _digits8(wf, f)
                    if q + i + (f + 1 if dot else np.int64(0)) != end or end - p == 16 or i == 8 or i + f == 0:
                        s = p
                        p, v, kind = _number(b, p, n)
                        if kind == 1:
                            if K == odd.shape[0]:
                                return FAIL_CAPACITY, T, O, M, K
                            odd[K, 0] = O
                            odd[K, 1] = j * NUM_FIELDS + k
                            odd[K, 2] = s
                            odd[K, 3] = p
                            K += 1
                            v = 0.0
                        elif kind == 2:
                            return FAIL_NUMBER, T, O, M, K
                    else:
                        p = end
                        kind = 0
                        v = float(np.int64(mant)) / _P10[f]
                        v = -v if neg else v
                    v32 = np.float32(v)
                    if k == NUM_FIELDS - 1 and kind == 0 and not (v32 == 0 or v32 == 1 or v32 == 2):
                        return FAIL_TRACKING, T, O, M, K  # as _assemble checks it: on the float32 (odd: the caller)
                    vals[O, j, k] = v32
                    c = _byte(b, p)
                    if k < NUM_FIELDS - 1:
                        if c == 32 and _byte(b, p + 1) > 32:  # the usual single space inside a row
                            p += 1
                        else:
                            p, nl = _skip(b, p, n)
                            if nl != 0 or p == n:
                                return FAIL_LINE, T, O, M, K
                    elif c == 13 and _byte(b, p + 1) == 10 and _byte(b, p + 2) > 32:  # the usual CRLF
                        p += 2
                    elif c == 10 and _byte(b, p + 1) > 32:
                        p += 1
                    else:
                        p, nl = _skip(b, p, n)
                        if nl == 0 and p < n:
                            return FAIL_LINE, T, O, M, K
            O += 1
    if p < n:
        return FAIL_TRAILING, T, O, M, K
    return OK, T, O, M, K


@_jit
def scan_skeleton(b, n):  # noqa: ANN001, ANN201
    """Parse a ``.skeleton`` file: (status, T, full (T, M, 25, 12) float32, present (T, M) bool,
    body ID byte spans (M, 2), odd tokens (K, 3): flat index into full, start, end).

    ``b`` (uint8) holds the file's n bytes followed by at least ``PAD`` spaces. Status 0 is a
    well-formed file (odd tokens are 0 in ``full`` until the caller converts them); any other
    status leaves the file to the strict parser (the arrays are then empty).
    """
    cap = n // _MIN_OCC_BYTES + 1
    vals = np.empty((cap, NUM_JOINTS, NUM_FIELDS), np.float32)
    occ_t = np.empty(cap, np.int64)
    occ_m = np.empty(cap, np.int64)
    id_span = np.empty((cap, 2), np.int64)
    odd = np.empty((MAX_ODD, 4), np.int64)
    status, T, O, M, K = _walk(b, n, vals, occ_t, occ_m, id_span, odd)
    if status == OK and T * M * (NUM_JOINTS * NUM_FIELDS * 4) > max(DENSE_FLOOR_BYTES, DENSE_PER_FILE_BYTE * n):
        claimed = np.empty((1, 2), np.int64)  # (frames, bodies) for the caller's message
        claimed[0, 0] = T
        claimed[0, 1] = M
        return (
            FAIL_DENSE,
            0,
            np.zeros((0, 0, NUM_JOINTS, NUM_FIELDS), np.float32),
            np.zeros((0, 0), np.bool_),
            claimed,
            np.empty((0, 3), np.int64),
        )
    if status != OK:
        T = M = O = K = 0
    full = np.zeros((T, M, NUM_JOINTS, NUM_FIELDS), np.float32)
    present = np.zeros((T, M), np.bool_)
    for o in range(O):
        full[occ_t[o], occ_m[o]] = vals[o]
        present[occ_t[o], occ_m[o]] = True
    flat = np.empty((K, 3), np.int64)
    for i in range(K):
        o = odd[i, 0]
        flat[i, 0] = (occ_t[o] * M + occ_m[o]) * (NUM_JOINTS * NUM_FIELDS) + odd[i, 1]
        flat[i, 1] = odd[i, 2]
        flat[i, 2] = odd[i, 3]
    return status, T, full, present, id_span[:M].copy(), flat
