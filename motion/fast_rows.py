"""A faster reader of a BVH motion block's rows, for the common spelling only (a speed trick).

A block whose lines are numbers in JSON's grammar separated by single spaces is a JSON array
once the spaces are commas: orjson checks every number of it, and only the rows a request keeps
become float64. Anything else (tabs, runs of spaces, "+1", ".5", "nan", blank lines, a number
out of range) returns None, and :func:`motion.bvh.load_values` (``np.loadtxt``, the plain reader
and this one's reference in the tests) reads the block. Read in slices cut at line ends: one
call over a long block would hold the GIL for its length.
"""

from __future__ import annotations

import re

import numpy as np
from dmin.motion import jit
from dmin.motion.bvh import _SLICE_CHARS, line_slices
from orjson import loads

Array = np.ndarray

_NUMERIC = b"0123456789.-+eE \n"
# JSON reads "-0" as the integer 0, BVH readers as -0.0.
_MINUS_ZERO = re.compile(rb"-0(?![0-9.eE])")


def read_rows(block: str, total: int, num_channels: int, start: int, stop: int) -> Array | None:
    """Rows [start, stop) of the (total, num_channels) numbers of ``block`` as (stop - start,
    num_channels) float64, every row checked; None when this reader cannot vouch for the whole
    block. ``block`` has no whitespace at either end."""
    if jit.ENABLED and block.isascii():
        out = np.empty((stop - start, num_channels))
        if scan(np.frombuffer(block.encode("ascii"), dtype=np.uint8), total, num_channels, start, stop, out):
            return out
    kept: list[Array] = []
    row = 0
    for piece in line_slices(block, _SLICE_CHARS):
        try:
            b = piece.encode("ascii")
        except UnicodeEncodeError:
            return None
        if b.translate(None, _NUMERIC):
            return None
        if b" \n" in b:
            b = b.replace(b" \n", b"\n")  # writers that end every line with a space
        if b.endswith(b" "):
            b = b[:-1]  # the same, for the slice's last line
        lines = b.split(b"\n")
        if row + len(lines) > total:
            return None
        try:
            rows = loads(b"[[" + b"],[".join(lines).replace(b" ", b",") + b"]]")
        except ValueError:
            return None
        if set(map(len, rows)) != {num_channels}:
            return None
        lo, hi = max(start, row), min(stop, row + len(lines))
        if lo < hi:
            if _MINUS_ZERO.search(b"\n".join(lines[lo - row : hi - row])):
                return None  # a kept "-0" (orjson's integer 0) is np.loadtxt's to read
            kept.append(np.array(rows[lo - row : hi - row], dtype=np.float64))
        row += len(lines)
    if row != total:
        return None
    return np.concatenate(kept) if kept else np.zeros((0, num_channels))


# 10**k, k <= 22: exact in float64, so that m * 10**k and m / 10**k (m < 2**53) round once.
_POW10 = np.array([10.0**k for k in range(23)])


def scan(buf: Array, total: int, nc: int, start: int, stop: int, out: Array) -> bool:
    """The block as bytes (uint8): the numbers of rows [start, stop) into ``out`` (stop - start,
    nc), every row checked; False where this scan cannot vouch for the result, and the orjson
    path above decides (which may hand the block to np.loadtxt).

    It takes a subset of what that path takes: numbers in JSON's grammar whose digits, as one
    integer m, stay below 2**53 and whose decimal exponent e is at most 22 in size (every
    ``%.6f`` of a BVH writer), separated by single spaces, rows by newlines (one space may end
    a row). Then m * 10**e or m / 10**-e is one correctly rounded operation, the double that
    strtod and orjson give ("-0" included, which becomes -0.0 as np.loadtxt reads it). Compiled
    by :mod:`dmin.motion.jit` (with the GIL released); plain Python is too slow to be worth it,
    so the caller uses it only when compiled."""
    n = buf.shape[0]
    i = 0
    row = 0
    col = 0
    while i < n:
        if row >= total or col >= nc:
            return False
        neg = buf[i] == 45
        if neg:
            i += 1
            if i >= n:
                return False
        c = buf[i]
        if c < 48 or c > 57:
            return False
        m = 0
        digits = 0
        if c == 48:  # JSON: a lone 0 before the point, no leading zeros
            i += 1
            if i < n and 48 <= buf[i] <= 57:
                return False
        else:
            while i < n and 48 <= buf[i] <= 57:
                m = m * 10 + (buf[i] - 48)
                digits += 1
                i += 1
                if digits > 15:
                    return False
        e = 0
        if i < n and buf[i] == 46:
            i += 1
            if i >= n or not 48 <= buf[i] <= 57:
                return False
            while i < n and 48 <= buf[i] <= 57:
                m = m * 10 + (buf[i] - 48)
                digits += 1
                e -= 1
                i += 1
                if digits > 15:
                    return False
        if i < n and (buf[i] == 101 or buf[i] == 69):
            i += 1
            sign = 1
            if i < n and (buf[i] == 43 or buf[i] == 45):
                sign = -1 if buf[i] == 45 else 1
                i += 1
            if i >= n or not 48 <= buf[i] <= 57:
                return False
            x = 0
            while i < n and 48 <= buf[i] <= 57:
                x = x * 10 + (buf[i] - 48)
                i += 1
                if x > 400:
                    return False
            e += sign * x
        if m == 0:
            v = 0.0
        elif 0 <= e <= 22:
            v = m * _POW10[e]
        elif -22 <= e < 0:
            v = m / _POW10[-e]
        else:
            return False
        if neg:
            v = -v
        if start <= row < stop:
            out[row - start, col] = v
        col += 1
        if i == n:
            break
        c = buf[i]
        if c == 32:
            i += 1
            if i < n and buf[i] == 10:
                c = 10
            else:
                continue
        if c != 10 or col != nc:
            return False
        row += 1
        col = 0
        i += 1
        if i == n:
            return False  # the block ends with a newline: stripped blocks never do
    return col == nc and row + 1 == total


JIT = ("scan",)


def warm() -> None:
    """Call the kernel once, compiling or loading it."""
    out = np.empty((1, 2))
    scan(np.frombuffer(b"1.5 -2\n3 4e-2", dtype=np.uint8), 2, 2, 1, 2, out)
