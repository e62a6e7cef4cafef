"""motion.fast_rows against the plain reader (motion.bvh.load_values, np.loadtxt)."""

from __future__ import annotations

import random

import numpy as np
import pytest
from dmin.motion import fast_rows, jit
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


needs_jit = pytest.mark.skipif(not jit.enable(), reason="numba is not installed (the jit extra)")


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("slice_", [3, 40, 1 << 18])
def test_read_rows_is_the_plain_reader_or_refuses(monkeypatch: pytest.MonkeyPatch, slice_: int, compiled: bool) -> None:
    """Wherever read_rows answers, its rows are the plain reader's to the bit (the sign of zero
    included) and the plain reader accepts the block; and it answers on the common spelling.
    Compiled: through scan first (then the orjson path where scan declines)."""
    if compiled and not jit.enable():
        pytest.skip("numba is not installed (the jit extra)")
    monkeypatch.setattr(jit, "ENABLED", compiled)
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


def _scan(block: str, total: int, c: int, start: int, stop: int) -> np.ndarray | None:
    out = np.full((stop - start, c), np.nan)
    ok = fast_rows.scan(np.frombuffer(block.encode("ascii"), dtype=np.uint8), total, c, start, stop, out)
    return out if ok else None


@needs_jit
def test_scan_is_the_plain_reader_or_declines() -> None:
    """The compiled scan alone: where it answers, the plain reader's rows to the bit, and it
    answers most well-formed blocks."""
    rng = random.Random(7)
    answered = 0
    for _ in range(4000):
        block, total, c = _block(rng)
        start = rng.randint(0, total)
        stop = rng.randint(start, total)
        got = _scan(block, total, c, start, stop)
        if got is None:
            continue
        answered += 1
        plain = load_values(block, total, c)
        assert plain is not None, block
        want = plain[start:stop]
        assert np.array_equal(got, want) and np.array_equal(np.signbit(got), np.signbit(want)), block
    assert answered > 500


@needs_jit
@pytest.mark.parametrize("fmt", ["%.6f", "%.3f", "%.15g", "%.17g", "%r", "%.3e"])
def test_scan_rounds_as_strtod(fmt: str) -> None:
    """Numbers as writers print them, from tiny to large: the same double as float(), or a
    decline (more than 15 digits, an exponent past 22), never another value."""
    rng = np.random.default_rng(3)
    x = rng.normal(size=3000) * 10.0 ** rng.integers(-12, 8, size=3000)  # %.6f: at most 15 digits
    words = [fmt % v for v in x]
    block = "\n".join(" ".join(words[k : k + 3]) for k in range(0, len(words), 3))
    got = _scan(block, 1000, 3, 0, 1000)
    if got is None:  # then every number must be one the scan may decline
        assert fmt in ("%.17g", "%r", "%.15g")
        return
    assert np.array_equal(got.ravel(), np.array([float(w) for w in words]))


@needs_jit
@pytest.mark.parametrize(
    "block, ok",
    [("1 2\n3 4", True), ("1 2 \n3 4", True), ("1 2\n\n3 4", False), ("1 2\n3", False), ("1 2\n3 4 5", False),
     ("1  2\n3 4", False), ("1\t2\n3 4", False), ("01 2\n3 4", False), ("+1 2\n3 4", False), (".5 2\n3 4", False),
     ("1. 2\n3 4", False), ("1e 2\n3 4", False), ("1e400 2\n3 4", False), ("1e-30 2\n3 4", False), ("0e-30 2\n3 4", True),
     ("- 2\n3 4", False), ("1 2\n3 4\n5 6", False), ("1 2\n3 4\n", False), ("1234567890123456 2\n3 4", False),
     ("123456789012345 2\n3 4", True), ("1 2\n3 4e22", True), ("1 2\n3 4e23", False), ("-0 -0.0\n0 1E+2", True)],
)  # fmt: skip
def test_scan_grammar(block: str, ok: bool) -> None:
    got = _scan(block, 2, 2, 0, 2)
    assert (got is not None) == ok, block
    if ok:
        assert got is not None
        want = np.array([[float(w) for w in line.split()] for line in block.split("\n")])
        assert np.array_equal(got, want) and np.array_equal(np.signbit(got), np.signbit(want))
