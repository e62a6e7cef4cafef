"""motion.fast_rows against the plain reader (motion.bvh.load_values, np.loadtxt)."""

from __future__ import annotations

import random

import numpy as np
import pytest
from dmin.motion import fast_rows
from dmin.motion.bvh import load_values

TOKENS = ["0", "1", "-0", "-0.0", "-0e5", "1.5", "-2.25e3", "1e-5", "1E+2", "12", "-7", "-1e-400", "1e400",
          "+1", ".5", "1.", "01", "nan", "inf", "1_0"]  # fmt: skip


def _block(rng: random.Random) -> tuple[str, int, int]:
    c, f = rng.randint(1, 5), rng.randint(1, 8)
    lines = []
    for _ in range(f):
        k = c if rng.random() > 0.1 else rng.randint(0, c + 1)
        sep = " " if rng.random() > 0.05 else rng.choice(["  ", "\t"])
        line = sep.join(rng.choice(TOKENS[:12]) if rng.random() > 0.1 else rng.choice(TOKENS) for _ in range(k))
        lines.append(line + (" " if rng.random() < 0.2 else ""))
    if rng.random() < 0.05:
        lines.insert(rng.randint(0, len(lines)), "")
    total = f if rng.random() > 0.1 else max(1, f + rng.choice([-1, 1]))
    return "\n".join(lines).strip(), total, c


@pytest.mark.parametrize("slice_", [3, 40, 1 << 18])
def test_read_rows_is_the_plain_reader_or_refuses(monkeypatch: pytest.MonkeyPatch, slice_: int) -> None:
    """Wherever read_rows answers, its rows are the plain reader's to the bit (the sign of zero
    included) and the plain reader accepts the block; and it answers on the common spelling."""
    monkeypatch.setattr(fast_rows, "_SLICE_CHARS", slice_)
    rng = random.Random(slice_)
    answered = 0
    for _ in range(4000):
        block, total, c = _block(rng)
        start = rng.randint(0, total)
        stop = rng.randint(start, total)
        got = fast_rows.read_rows(block, total, c, start, stop)
        plain = load_values(block, total, c)
        if got is None:
            continue
        answered += 1
        assert plain is not None, block
        want = plain[start:stop]
        assert got.shape == want.shape
        assert np.array_equal(got, want) and np.array_equal(np.signbit(got), np.signbit(want)), block
    assert answered > 500


def test_read_rows_answers_the_bundled_clips() -> None:
    """The spelling writers use (ours included) takes the fast path."""
    from pathlib import Path

    for name in ("walk.bvh", "wave.bvh"):
        text = (Path(__file__).resolve().parent.parent / "service" / "examples" / name).read_text()
        block = text[text.index("\n", text.index("Frame Time:")) + 1 :].strip()
        f = int(text.split("Frames:")[1].split()[0])
        c = len(block.split("\n")[0].split())
        got = fast_rows.read_rows(block, f, c, 0, f)
        assert got is not None
        np.testing.assert_array_equal(got, load_values(block, f, c))
