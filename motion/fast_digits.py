"""The text of fixed-point numbers from their rounded digits, in one compiled pass: a speed trick for
:func:`dmin.motion.bvh.format_rows`.

``format_rows`` decides every number's digits (the rounded integer of its magnitude times
10**precision, with printf's answer near rounding ties) and then spells them, in numpy, one digit
position of the whole block at a time. :func:`spell` writes the same bytes number by number,
compiled by :mod:`dmin.motion.jit` (with the GIL released); ``format_rows`` calls it when the
kernels are on, and the tests compare both spellings to the character. :func:`spell_json` writes
the same digits as a nested JSON array, for the service's answers (:mod:`dmin.service.jsonio`).
"""

from __future__ import annotations

import numpy as np

Array = np.ndarray

# Below FAST_ABS, |x| * 10**precision is exact to ~1e-4 of a unit in the last digit; closer than
# TIE to a rounding tie, Python's correctly rounded printf decides (motion.bvh.rounded_digits).
FAST_ABS = 1e6
TIE = 1e-3


def spell(q: Array, neg: Array, precision: int, out: Array) -> int:
    """Rows of numbers into ``out`` (uint8, at least R * (C * (precision + 22) + 1) long): q (R,
    C) the rounded digits as whole floats (|x| * 10**precision, below 2**53), neg (R, C) the sign
    bits; numbers joined by single spaces, each row ended by a newline. -> the bytes written."""
    rows, cols = q.shape
    scale = 10**precision
    k = 0
    for r in range(rows):
        for c in range(cols):
            if c:
                out[k] = 32
                k += 1
            qi = np.int64(q[r, c])
            ip = qi // scale
            fp = qi - ip * scale
            if neg[r, c]:
                out[k] = 45
                k += 1
            nd = 1
            t = ip
            while t >= 10:
                t //= 10
                nd += 1
            for d in range(nd - 1, -1, -1):
                out[k + d] = 48 + ip % 10
                ip //= 10
            k += nd
            if precision:
                out[k] = 46
                k += 1
                for d in range(precision - 1, -1, -1):
                    out[k + d] = 48 + fp % 10
                    fp //= 10
                k += precision
        out[k] = 10
        k += 1
    return k


def spell_json(v: Array, precision: int, groups: Array, out: Array) -> int:
    """Numbers already rounded to ``precision`` decimals as one nested JSON array into ``out``
    (uint8, at least N * (precision + 20 + 2 * k) + 2 long): v (N,) the numbers (C order of an
    array of any shape), groups (k,) the sizes of the nested arrays, innermost first (for an
    (a, b, c) array: c, b * c, a * b * c). A number's fraction loses its trailing zeros down to
    one digit, as the shortest repr writes a number of that many decimals ("1.0", "-0.5",
    "0.711347"). -> the bytes written, or -1 for a number that is not finite or too large for
    its digits (|v| * 10**precision from 2**52). As ``v`` is rounded, |v| * 10**precision lies
    next to an integer and its rounding is the decimal's: no printf is needed near ties."""
    scale = 10**precision
    k = 0
    n = v.shape[0]
    seen = np.zeros(groups.shape[0], dtype=np.int64)  # numbers so far in each open array
    for i in range(n):
        x = v[i]
        s = abs(x) * scale
        if not s < 4503599627370496.0:  # 2**52; NaN fails too
            return -1
        for j in range(groups.shape[0]):
            if seen[j] == 0:
                out[k] = 91
                k += 1
        # The sign and digits as in spell, written out again: as a shared compiled function they
        # made both kernels a third slower (numba does not inline one kernel into another).
        qi = np.int64(np.rint(s))
        ip = qi // scale
        fp = qi - ip * scale
        if np.signbit(x):
            out[k] = 45
            k += 1
        nd = 1
        t = ip
        while t >= 10:
            t //= 10
            nd += 1
        for d in range(nd - 1, -1, -1):
            out[k + d] = 48 + ip % 10
            ip //= 10
        k += nd
        out[k] = 46
        k += 1
        keep = precision
        while keep > 1 and fp % 10 == 0:
            fp //= 10
            keep -= 1
        if precision == 0:
            keep = 1
        for d in range(keep - 1, -1, -1):
            out[k + d] = 48 + fp % 10
            fp //= 10
        k += keep
        for j in range(groups.shape[0]):
            seen[j] += 1
            if seen[j] == groups[j]:
                out[k] = 93
                k += 1
                seen[j] = 0
        if i + 1 < n:
            out[k] = 44
            k += 1
    return k


def round_digits(v: Array, precision: int, q: Array, neg: Array, slow: Array) -> int:
    """:func:`dmin.motion.bvh.rounded_digits`'s numpy passes in one loop: for v (N,) writes q
    (N,) = rint(|v| * 10**precision), neg (N,) the sign bits, and slow (N,) the numbers within
    :data:`TIE` of a rounding tie or from :data:`FAST_ABS` on, which the caller formats with
    printf. -> how many are slow, or -1 where a number is not finite or |v| * 10**precision
    reaches 2**52."""
    scale = 10.0**precision
    count = 0
    for i in range(v.shape[0]):
        x = v[i]
        a = abs(x)
        s = a * scale
        if not s < 4503599627370496.0:  # 2**52; NaN fails too
            return -1
        q[i] = np.rint(s)
        neg[i] = np.signbit(x)
        far = abs(s - np.floor(s) - 0.5) < TIE or a >= FAST_ABS
        slow[i] = far
        count += far
    return count


JIT = ("spell", "spell_json", "round_digits")


def warm() -> None:
    """Call each kernel once, compiling or loading it."""
    spell(np.array([[1500000.0, 250000.0]]), np.array([[True, False]]), 6, np.zeros(64, dtype=np.uint8))
    spell_json(np.array([-1.5, 0.25]), 6, np.array([2], dtype=np.int64), np.zeros(80, dtype=np.uint8))
    v = np.array([-1.5, 0.25])
    round_digits(v, 6, np.empty(2), np.empty(2, dtype=np.bool_), np.empty(2, dtype=np.bool_))
