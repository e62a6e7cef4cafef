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
