"""The text of fixed-point numbers from their rounded digits, in one compiled pass: a speed trick for
:func:`dmin.motion.bvh.format_rows`.

``format_rows`` decides every number's digits (the rounded integer of its magnitude times
10**precision, with printf's answer near rounding ties) and then spells them, in numpy, one digit
position of the whole block at a time. :func:`spell` writes the same bytes number by number,
compiled by :mod:`dmin.motion.jit` (with the GIL released); ``format_rows`` calls it when the
kernels are on, and the tests compare both spellings to the character.
"""

from __future__ import annotations

import numpy as np

Array = np.ndarray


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


JIT = ("spell",)


def warm() -> None:
    """Call the kernel once, compiling or loading it."""
    spell(np.array([[1500000.0, 250000.0]]), np.array([[True, False]]), 6, np.zeros(64, dtype=np.uint8))
