"""BVH reading and writing.

``read_bvh(path, limits) -> Motion`` for a file, ``parse_bvh(text_or_bytes, limits) -> Motion``
for content, and ``write_bvh(m) -> str``. The :class:`Motion` has
``lrot`` (F, J, 4) unit quaternions (w, x, y, z), sign-unrolled in time, ``lpos`` (F, J, 3),
``offsets`` (J, 3), ``parents`` (J,), ``channels`` (J,) tuples of channel names in file order,
``end_sites`` {joint index: (3,) offset} and ``frame_time`` seconds.

Conventions:

* Joints are numbered in file order (depth-first, parents before children).
* A joint's rotation channels, read left to right, are an intrinsic Euler rotation in that order
  ("Zrotation Xrotation Yrotation" -> order "ZXY", R = Rz Rx Ry); any order, and any subset of
  the three axes, is accepted.
* Position channels *replace* the joint's OFFSET (as Blender reads BVH): ``lpos`` is the
  OFFSET with the animated axes overwritten. Joints without position channels keep the OFFSET.
* Channels may come in any order (rotations before positions is fine); 0 to 6 per joint.
* ``Frames:`` may be followed by tabs or spaces; CRLF, CR and LF line ends; scientific notation.

Every problem with the input raises :class:`BVHError` (a ``ValueError``) with ``.line`` (the
1-based line number, or None) and a plain message; nothing else escapes for bad content. Sizes
are bounded by :class:`BVHLimits`. The motion block is parsed with ``np.loadtxt`` (C speed);
only when that fails is the block re-read line by line to say exactly what is wrong.

The writer keeps the joint order, each joint's channel layout and the frame time. Euler angles
are written in scipy's canonical ranges (first and last angle in [-180, 180], middle in
[-90, 90] for Tait-Bryan orders), so input angles in those ranges (all of the Bandai data) are
reproduced exactly; others come back as the same rotation with different numbers.
"""

from __future__ import annotations

import io
import os
import re
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from dmin.motion import fast_digits, jit, quat
from dmin.motion.clip import POSITION_CHANNELS, ROTATION_CHANNELS, Motion

Array = np.ndarray

__all__ = ["BVHError", "BVHLimits", "ChannelLayout", "channel_layout", "read_bvh", "parse_bvh", "write_bvh"]


class BVHError(ValueError):
    """A malformed or unsupported BVH. ``line`` is the 1-based line number, or None."""

    def __init__(self, message: str, line: int | None = None) -> None:
        self.message = message
        self.line = line
        super().__init__(f"line {line}: {message}" if line is not None else message)


@dataclass(frozen=True)
class BVHLimits:
    """Upper bounds that protect a service from hostile or runaway input."""

    max_joints: int = 256
    max_frames: int = 100_000
    max_bytes: int = 256 * 1024 * 1024


DEFAULT_LIMITS = BVHLimits()

# Canonical spelling of each channel name, looked up case-insensitively.
_CHANNELS = {c.lower(): c for c in (*POSITION_CHANNELS, *ROTATION_CHANNELS)}
_AXIS = {"X": 0, "Y": 1, "Z": 2}
KEYWORDS = {"{", "}", "JOINT", "End", "OFFSET", "CHANNELS", "ROOT", "MOTION"}


def writable_name(name: str) -> bool:
    """Whether a joint name survives a BVH file: read back as written (printable, single spaces,
    none at the ends, no braces) and not a keyword. (The reader keeps runs of spaces too; the
    JSON form stays with single ones, what every BVH tool reads alike.)"""
    return (
        bool(name)
        and name.isprintable()
        and name == name.strip()
        and "  " not in name
        and "{" not in name
        and "}" not in name
        and name.split(" ")[0] not in KEYWORDS
    )
_TOKEN = re.compile(r"[{}]|[^\s{}]+")
# ASCII digits only: ``\d`` and ``str.isdigit`` also take Arabic-Indic, fullwidth and superscript
# digits, which ``float``/``int`` read (or refuse with a ValueError that is not a BVHError), and
# ``float`` takes underscores; np.loadtxt, which reads the frame rows, refuses all of those.
NUMBER = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?\Z")
_NUMBER = NUMBER
_COUNT = re.compile(r"[0-9]+\Z")
_NONFINITE = re.compile(r"[+-]?(?:nan|inf|infinity)\Z", re.IGNORECASE)
_MOTION = re.compile(r"^[ \t]*MOTION[ \t]*$", re.MULTILINE)
_FRAMES = re.compile(r"\s*Frames\s*:\s*(\S*)\s*\Z")
_FRAME_TIME = re.compile(r"\s*Frame\s+Time\s*:\s*(\S*)\s*\Z")


# ----------------------------------------------------------------------------- reading


def read_bvh(path: str | os.PathLike[str], limits: BVHLimits | None = None) -> Motion:
    """Read a BVH file (:func:`parse_bvh` reads BVH content). I/O problems raise ``OSError``;
    bad content raises :class:`BVHError`."""
    if not isinstance(path, str | os.PathLike):
        raise TypeError(f"read_bvh expects a path, not {type(path).__name__} (parse_bvh reads content)")
    limits = limits or DEFAULT_LIMITS
    size = os.path.getsize(path)
    if size > limits.max_bytes:
        raise BVHError(f"file is {size} bytes, more than the limit of {limits.max_bytes}")
    with open(path, "rb") as f:
        data = f.read(limits.max_bytes + 1)
    return parse_bvh(data, limits)


def parse_bvh(text: str | bytes, limits: BVHLimits | None = None) -> Motion:
    """Parse BVH content (text, or bytes decoded as UTF-8)."""
    limits = limits or DEFAULT_LIMITS
    text = _decode(text, limits)
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")

    m = _MOTION.search(text)
    header = text if m is None else text[: m.start()]
    skel = _parse_hierarchy(header, limits, eof_line=header.count("\n") + 1)
    if m is None:
        raise BVHError("no MOTION section (truncated file?)", header.count("\n") + 1)
    motion_line = header.count("\n") + 1

    pos = m.end()
    frames_line, frames_text, pos = _next_line(text, pos, motion_line)
    if frames_text is None:
        raise BVHError("missing 'Frames:' line after MOTION (truncated file?)", motion_line)
    mf = _FRAMES.match(frames_text)
    if mf is None:
        raise BVHError(f"expected 'Frames: N', found {_clip(frames_text)!r}", frames_line)
    num_frames = count(mf.group(1), limits.max_frames)
    if num_frames is None:
        raise BVHError(f"frame count {_clip(mf.group(1))!r} is not a non-negative integer", frames_line)
    if num_frames == 0:
        raise BVHError("the file has zero frames", frames_line)
    if num_frames > limits.max_frames:
        raise BVHError(f"{_clip(mf.group(1), 20)} frames, more than the limit of {limits.max_frames}", frames_line)

    ft_line, ft_text, pos = _next_line(text, pos, frames_line)
    if ft_text is None:
        raise BVHError("missing 'Frame Time:' line (truncated file?)", frames_line)
    mt = _FRAME_TIME.match(ft_text)
    if mt is None:
        raise BVHError(f"expected 'Frame Time: seconds', found {_clip(ft_text)!r}", ft_line)
    frame_time = _number(mt.group(1), ft_line, "frame time")
    if frame_time <= 0.0:
        raise BVHError(f"frame time must be positive, got {_clip(mt.group(1))}", ft_line)

    num_channels = sum(len(c) for c in skel.channels)
    if num_channels == 0:
        raise BVHError("the hierarchy declares no channels, so there is no motion to read", motion_line)
    # ``pos`` sits on the newline that ends the Frame Time line; the block starts after it.
    values = _parse_values(text[pos + 1 :], ft_line + 1, num_frames, num_channels)
    return _build_motion(skel, values, frame_time)


def parse_hierarchy(header: str, limits: BVHLimits | None = None) -> Motion:
    """The skeleton of a BVH text's HIERARCHY part (the text before its MOTION line) as a
    Motion with no frames, read and checked exactly as :func:`parse_bvh` reads it."""
    limits = limits or DEFAULT_LIMITS
    header = _decode(header, limits)  # NUL bytes and the size, as parse_bvh checks them first
    skel = _parse_hierarchy(header, limits, eof_line=header.count("\n") + 1)
    return _build_motion(skel, np.zeros((0, sum(len(c) for c in skel.channels))), 1.0)


def _decode(text: str | bytes, limits: BVHLimits) -> str:
    if isinstance(text, bytes):
        if len(text) > limits.max_bytes:
            raise BVHError(f"input is {len(text)} bytes, more than the limit of {limits.max_bytes}")
        raw = text
        try:
            text = raw.decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            line = raw.count(b"\n", 0, exc.start) + 1
            raise BVHError(f"not a text file: invalid UTF-8 at byte {exc.start}", line) from None
    elif len(text) > limits.max_bytes:
        # Characters, not encoded bytes: encoding megabytes only to count them is not worth it.
        raise BVHError(f"input is {len(text)} characters, more than the limit of {limits.max_bytes} bytes")
    elif text.startswith("\ufeff"):
        text = text[1:]
    nul = text.find("\x00")
    if nul >= 0:
        raise BVHError("not a text file: it contains NUL bytes", text.count("\n", 0, nul) + 1)
    return text


def count(tok: str, limit: int) -> int | None:
    """A header count (``Frames:``, ``CHANNELS``) in ASCII digits, or None when ``tok`` is not
    one. A count with more digits than ``limit`` has is returned as ``10 * limit + 1`` (over any
    limit check) without converting it: ``int`` refuses strings of more than 4300 digits."""
    if not _COUNT.match(tok):
        return None
    digits = tok.lstrip("0") or "0"
    if len(digits) > len(str(limit)):
        return 10 * limit + 1
    return int(digits)


def _clip(s: str, n: int = 40) -> str:
    return s if len(s) <= n else s[:n] + "..."


def _number(tok: str, line: int, what: str) -> float:
    if _NUMBER.match(tok):
        v = float(tok)
        if not np.isfinite(v):
            raise BVHError(f"{what} {_clip(tok)} is too large for a float (infinity is not allowed)", line)
        return v
    if _NONFINITE.match(tok):
        raise BVHError(f"{what} is {tok}; NaN and infinity are not allowed", line)
    raise BVHError(f"{what}: {_clip(tok)!r} is not a number", line)


def _next_line(text: str, pos: int, line: int) -> tuple[int, str | None, int]:
    """The next non-blank line after ``pos`` (which sits at the end of line ``line``):
    (its line number, its text or None at end of input, the position after it)."""
    while True:
        nl = text.find("\n", pos)
        if nl < 0:
            return line, None, len(text)
        start = nl + 1
        line += 1
        end = text.find("\n", start)
        end = len(text) if end < 0 else end
        s = text[start:end]
        if s.strip():
            return line, s, end
        pos = end
        if end == len(text):
            return line, None, end


@dataclass
class _Skeleton:
    names: list[str]
    parents: list[int]
    offsets: list[tuple[float, float, float]]
    channels: list[tuple[str, ...]]
    end_sites: dict[int, Array]


class _Tokens:
    def __init__(self, header: str, eof_line: int) -> None:
        self.toks: list[tuple[str, int]] = []
        self.spans: list[tuple[int, int]] = []  # each token's columns in its line
        self.lines = header.split("\n")
        for i, line in enumerate(self.lines, start=1):
            for m in _TOKEN.finditer(line):
                self.toks.append((m.group(), i))
                self.spans.append(m.span())
        self.i = 0
        self.eof_line = eof_line

    def peek(self) -> tuple[str, int] | None:
        return self.toks[self.i] if self.i < len(self.toks) else None

    def next(self, expected: str) -> tuple[str, int]:
        if self.i >= len(self.toks):
            raise BVHError(f"unexpected end of the hierarchy: expected {expected} (truncated file?)", self.eof_line)
        tok = self.toks[self.i]
        self.i += 1
        return tok

    def expect(self, word: str) -> int:
        tok, line = self.next(repr(word))
        if tok != word:
            raise BVHError(f"expected {word!r}, found {_clip(tok)!r}", line)
        return line

    def rest_of_line(self, line: int) -> list[str]:
        """The remaining tokens on ``line`` up to (not including) a brace."""
        out = []
        while self.i < len(self.toks) and self.toks[self.i][1] == line and self.toks[self.i][0] not in "{}":
            out.append(self.toks[self.i][0])
            self.i += 1
        return out

    def rest_as_text(self, line: int) -> str:
        """:meth:`rest_of_line` as the line spells it, from its first token to its last: a
        joint name keeps the spaces between its words (joining the tokens made "a  b" "a b",
        a name the client's own file does not have)."""
        first = self.i
        if not self.rest_of_line(line):
            return ""
        return self.lines[line - 1][self.spans[first][0] : self.spans[self.i - 1][1]]


def _parse_hierarchy(header: str, limits: BVHLimits, eof_line: int) -> _Skeleton:
    toks = _Tokens(header, eof_line)
    first = toks.peek()
    if first is None or first[0] != "HIERARCHY":
        found = "nothing" if first is None else repr(_clip(first[0]))
        raise BVHError(f"not a BVH file: expected 'HIERARCHY' at the start, found {found}", 1 if first is None else first[1])
    toks.next("HIERARCHY")
    kw, line = toks.next("'ROOT'")
    if kw != "ROOT":
        raise BVHError(f"expected 'ROOT', found {_clip(kw)!r}", line)

    skel = _Skeleton([], [], [], [], {})
    seen: dict[str, int] = {}
    shown: list[str] = []  # the names as errors quote them (a name may be megabytes long)
    # Stack of open joints: (joint index, line of its '{', has OFFSET, has CHANNELS).
    stack: list[list[int]] = []

    def open_joint(kw_line: int, parent: int) -> None:
        name = toks.rest_as_text(kw_line)
        if not name:
            raise BVHError("joint without a name", kw_line)
        if name in KEYWORDS:
            raise BVHError(f"joint named {_clip(name)!r}, a BVH keyword (missing name?)", kw_line)
        if name in seen:
            raise BVHError(f"duplicate joint name {_clip(name)!r} (first on line {seen[name]})", kw_line)
        if len(skel.names) >= limits.max_joints:
            raise BVHError(f"more than {limits.max_joints} joints (the limit)", kw_line)
        brace_line = toks.expect("{")
        seen[name] = kw_line
        skel.names.append(name)
        shown.append(_clip(name))
        skel.parents.append(parent)
        skel.offsets.append((0.0, 0.0, 0.0))
        skel.channels.append(())
        stack.append([len(skel.names) - 1, brace_line, 0, 0])

    open_joint(line, -1)
    while stack:
        top = stack[-1]
        j = top[0]
        tok, line = toks.next(f"'}}' to close joint {shown[j]!r} (opened on line {top[1]})")
        if tok == "OFFSET":
            if top[2]:
                raise BVHError(f"second OFFSET in joint {shown[j]!r}", line)
            skel.offsets[j] = _offset(toks, line)
            top[2] = 1
        elif tok == "CHANNELS":
            if top[3]:
                raise BVHError(f"second CHANNELS in joint {shown[j]!r}", line)
            skel.channels[j] = _channel_list(toks, line, shown[j])
            top[3] = 1
        elif tok == "JOINT":
            if not top[2]:
                raise BVHError(f"joint {shown[j]!r} has no OFFSET before its children", line)
            open_joint(line, j)
        elif tok == "End":
            toks.rest_of_line(line)  # "Site"
            toks.expect("{")
            site: tuple[float, float, float] | None = None
            while True:
                t, ln = toks.next(f"'}}' to close the End Site of {shown[j]!r}")
                if t == "}":
                    break
                if t != "OFFSET" or site is not None:
                    raise BVHError(f"unexpected {_clip(t)!r} in an End Site (only one OFFSET is allowed)", ln)
                site = _offset(toks, ln)
            if site is None:
                raise BVHError(f"End Site of {shown[j]!r} has no OFFSET", ln)
            if j in skel.end_sites:
                raise BVHError(f"joint {shown[j]!r} has more than one End Site", line)
            skel.end_sites[j] = np.array(site, dtype=np.float64)
        elif tok == "}":
            if not top[2]:
                raise BVHError(f"joint {shown[j]!r} has no OFFSET", line)
            stack.pop()
        else:
            raise BVHError(f"unexpected {_clip(tok)!r} in joint {shown[j]!r}", line)

    extra = toks.peek()
    if extra is not None:
        if extra[0] == "ROOT":
            raise BVHError("more than one ROOT hierarchy is not supported", extra[1])
        if extra[0] == "}":
            raise BVHError("unbalanced braces: '}' without a matching '{'", extra[1])
        raise BVHError(f"unexpected {_clip(extra[0])!r} after the hierarchy", extra[1])
    return skel


def _offset(toks: _Tokens, line: int) -> tuple[float, float, float]:
    vals: list[float] = []
    for _ in range(3):
        tok, ln = toks.next("three OFFSET numbers")
        if ln != line and not _NUMBER.match(tok):
            raise BVHError(f"OFFSET needs 3 numbers, found {len(vals)}", line)
        vals.append(_number(tok, ln, "OFFSET value"))
    return vals[0], vals[1], vals[2]


def _channel_list(toks: _Tokens, line: int, joint: str) -> tuple[str, ...]:
    tok, ln = toks.next("the channel count")
    n = count(tok, 6)
    if n is None:
        raise BVHError(f"CHANNELS count {_clip(tok)!r} is not an integer", ln)
    if n > 6:
        raise BVHError(f"joint {joint!r} declares {_clip(tok, 12)} channels; at most 6 are supported", ln)
    names: list[str] = []
    for k in range(n):
        t, ln = toks.next(f"{n} channel names")
        if t in KEYWORDS:
            raise BVHError(f"CHANNELS declares {n} channels but lists {k}", line)
        c = _CHANNELS.get(t.lower())
        if c is None:
            raise BVHError(f"unknown channel name {_clip(t)!r}", ln)
        if c in names:
            raise BVHError(f"channel {c} appears twice in joint {joint!r}", ln)
        names.append(c)
    return tuple(names)


# Blocks longer than this are read in slices cut at line ends: np.loadtxt holds the GIL for as
# long as its input is long, and a server's event loop would wait that long behind one request.
_SLICE_CHARS = 1 << 18


def line_slices(block: str, size: int) -> Iterator[str]:
    """``block`` in pieces of about ``size`` characters, cut at line ends (the breaks between
    pieces dropped), for the readers that let the GIL go between pieces."""
    pos, n = 0, len(block)
    while pos < n:
        end = block.find("\n", pos + size)
        end = n if end < 0 else end
        yield block[pos:end]
        pos = end + 1


def load_values(block: str, num_frames: int, num_channels: int) -> Array | None:
    """The (F, C) numbers of a motion block (``np.loadtxt``, C speed), or None when the block is
    not exactly that many finite numbers; :func:`parse_bvh` then says what is wrong."""
    parts: list[Array] = []
    for piece in line_slices(block, _SLICE_CHARS):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # "input contained no data": the shape check says it
                part = np.loadtxt(io.StringIO(piece), dtype=np.float64, comments=None, ndmin=2)
        except ValueError:
            return None
        if part.size:  # a slice of blank lines reads as (0, 0)
            if part.shape[1] != num_channels:
                return None
            parts.append(part)
    values = np.concatenate(parts) if parts else np.zeros((0, num_channels))
    if values.shape != (num_frames, num_channels) or not np.isfinite(values).all():
        return None
    return values


def _parse_values(block: str, first_line: int, num_frames: int, num_channels: int) -> Array:
    """The (F, C) motion values. ``first_line`` is the line number of ``block``'s first line."""
    values = load_values(block, num_frames, num_channels)
    if values is None:
        _diagnose_values(block, first_line, num_frames, num_channels)
        # The fast path and the diagnosis disagree only for exotic numbers loadtxt refuses.
        raise BVHError("the motion block could not be parsed", first_line)
    return values


def _diagnose_values(block: str, first_line: int, num_frames: int, num_channels: int) -> None:
    """Re-read the motion block line by line and raise a BVHError at the first problem."""
    row = 0
    last = first_line
    lines = block.split("\n")
    for i, line in enumerate(lines):
        toks = line.split()
        if not toks:
            continue
        ln = first_line + i
        last = ln
        if row >= num_frames:
            raise BVHError(f"more motion lines than 'Frames: {num_frames}'", ln)
        if len(toks) != num_channels:
            few = "too few" if len(toks) < num_channels else "too many"
            hint = " (truncated file?)" if len(toks) < num_channels and not any(t.split() for t in lines[i + 1 :]) else ""
            raise BVHError(
                f"{few} values: expected {num_channels} (one per channel), found {len(toks)}{hint}", ln
            )
        for k, t in enumerate(toks):
            _number(t, ln, f"value {k + 1}")
        row += 1
    if row < num_frames:
        raise BVHError(f"'Frames: {num_frames}' but only {row} motion lines (truncated file?)", last)


# ----------------------------------------------------------------------------- channel layout


@dataclass(frozen=True)
class ChannelLayout:
    """Where a skeleton's channels sit in a frame row of ``num_channels`` numbers. Rotations are
    grouped by Euler order, so that each order is one vectorised conversion."""

    num_channels: int
    pos_src: Array  # (P,) columns of the position channels
    pos_dst: Array  # (P,) their places in lpos flattened to (..., 3 J)
    rot_groups: tuple[tuple[str, Array, Array], ...]  # (order, joints (k,), columns (k, len(order)))
    write_index: Array  # (C,) each column's place in [lpos (F, 3 J) | Euler angles (F, 3 J)]


def channel_layout(channels: Sequence[tuple[str, ...]], order: Sequence[int] | None = None) -> ChannelLayout:
    """The layout of per-joint channel lists (canonical names) whose columns come joint by joint
    in ``order`` (the joint indices, i.e. file order, by default)."""
    nj = len(channels)
    pos_src: list[int] = []
    pos_dst: list[int] = []
    write: list[int] = []
    groups: dict[str, tuple[list[int], list[list[int]]]] = {}
    col = 0
    for j in range(nj) if order is None else order:
        rot = ""
        rot_cols: list[int] = []
        for c in channels[j]:
            if c in POSITION_CHANNELS:
                pos_src.append(col)
                pos_dst.append(3 * j + _AXIS[c[0]])
                write.append(3 * j + _AXIS[c[0]])
            else:
                write.append(3 * (nj + j) + len(rot))
                rot += c[0]
                rot_cols.append(col)
            col += 1
        if rot:
            js, cols = groups.setdefault(rot, ([], []))
            js.append(j)
            cols.append(rot_cols)
    return ChannelLayout(
        num_channels=col,
        pos_src=np.array(pos_src, dtype=np.int64),
        pos_dst=np.array(pos_dst, dtype=np.int64),
        rot_groups=tuple(
            (o, np.array(js, dtype=np.int64), np.array(cols, dtype=np.int64)) for o, (js, cols) in groups.items()
        ),
        write_index=np.array(write, dtype=np.int64),
    )


def rows_to_pose(layout: ChannelLayout, offsets: Array, values: Array) -> tuple[Array, Array]:
    """Channel rows (..., F, C) -> lrot (..., F, J, 4), sign-unrolled over F, and lpos
    (..., F, J, 3): the OFFSETs (J, 3) with the position channels written over them. Every step
    is elementwise or per clip, so a batch of clips gives each clip's own bits."""
    lead = values.shape[:-1]
    nj = len(offsets)
    lpos = np.broadcast_to(offsets, (*lead, nj, 3)).copy()
    if layout.pos_src.size:
        lpos.reshape(*lead, nj * 3)[..., layout.pos_dst] = values[..., layout.pos_src]
    lrot = quat.eye((*lead, nj))
    for order, js, cols in layout.rot_groups:
        lrot[..., js, :] = quat.from_euler(values[..., cols], order)
    return quat.unroll(lrot, axis=-3), lpos


def pose_to_rows(layout: ChannelLayout, lrot: Array, lpos: Array) -> Array:
    """lrot (F, J, 4), lpos (F, J, 3) -> channel rows (F, C). Euler angles come in scipy's
    canonical ranges; a partial rotation layout is decomposed with its missing axes last and
    keeps the first angles."""
    n, nj = lrot.shape[0], lrot.shape[1]
    euler = np.zeros((n, nj, 3))
    for order, js, _ in layout.rot_groups:
        full = order + "".join(a for a in "XYZ" if a not in order)
        with warnings.catch_warnings():
            # Gimbal lock: scipy zeroes the last angle, which still encodes the same rotation.
            warnings.simplefilter("ignore", UserWarning)
            euler[:, js, : len(order)] = quat.to_euler(lrot[:, js], full)[..., : len(order)]
    src = np.concatenate([np.asarray(lpos, dtype=np.float64).reshape(n, 3 * nj), euler.reshape(n, 3 * nj)], axis=1)
    return src[:, layout.write_index]


def _build_motion(skel: _Skeleton, values: Array, frame_time: float) -> Motion:
    offsets = np.array(skel.offsets, dtype=np.float64).reshape(len(skel.names), 3)
    lrot, lpos = rows_to_pose(channel_layout(skel.channels), offsets, values)
    return Motion(
        names=skel.names,
        parents=np.array(skel.parents, dtype=np.int64),
        offsets=offsets,
        lrot=lrot,
        lpos=lpos,
        frame_time=frame_time,
        channels=list(skel.channels),
        end_sites=skel.end_sites,
    )


# ----------------------------------------------------------------------------- writing


DEFAULT_ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
DEFAULT_JOINT_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")


def default_channels(m: Motion, tol: float = 1e-6) -> list[tuple[str, ...]]:
    """A layout for a Motion without one: 6 channels (positions, then ZXY rotations) for the
    root and for every joint whose ``lpos`` ever differs from its OFFSET, 3 for the others."""
    moving = np.abs(m.lpos - m.offsets[None]).max(axis=0).max(axis=-1) > tol if m.num_frames else np.zeros(m.num_joints, bool)
    return [DEFAULT_ROOT_CHANNELS if j == 0 or moving[j] else DEFAULT_JOINT_CHANNELS for j in range(m.num_joints)]


def write_bvh(m: Motion, precision: int = 6) -> str:
    """A BVH text for ``m``: its joint order (depth-first, children in index order, which is the
    file order of anything :func:`read_bvh` returned), channel layout and frame time."""
    parents = [int(p) for p in m.parents]
    num_joints = len(parents)
    if num_joints == 0 or parents[0] != -1 or any(p < 0 for p in parents[1:]):
        raise ValueError("a Motion needs exactly one root, joint 0")
    channels = list(m.channels) if m.channels else default_channels(m)
    children: list[list[int]] = [[] for _ in range(num_joints)]
    for j, p in enumerate(parents[1:], start=1):
        children[p].append(j)

    fmt = f"{{:.{precision}f}}"

    def vec(v: Array) -> str:
        return " ".join(fmt.format(float(x)) for x in v)

    out = ["HIERARCHY"]
    order: list[int] = []

    def emit(j: int, depth: int) -> None:
        ind = "\t" * depth
        order.append(j)
        out.append(f"{ind}{'ROOT' if depth == 0 else 'JOINT'} {m.names[j]}")
        out.append(f"{ind}{{")
        out.append(f"{ind}\tOFFSET {vec(m.offsets[j])}")
        out.append(f"{ind}\tCHANNELS {len(channels[j])}" + "".join(" " + c for c in channels[j]))
        for c in children[j]:
            emit(c, depth + 1)
        if j in m.end_sites:
            out.append(f"{ind}\tEnd Site")
            out.append(f"{ind}\t{{")
            out.append(f"{ind}\t\tOFFSET {vec(np.asarray(m.end_sites[j]))}")
            out.append(f"{ind}\t}}")
        out.append(f"{ind}}}")

    # Recursion depth is the hierarchy depth, bounded by BVHLimits.max_joints on read.
    emit(0, 0)
    if len(order) != num_joints:
        raise ValueError("the parents array does not describe one tree")

    # Columns in written order (depth-first), all frames at once.
    data = pose_to_rows(channel_layout(channels, order), m.lrot, m.lpos)
    out.append("MOTION")
    out.append(f"Frames: {m.num_frames}")
    out.append(f"Frame Time: {m.frame_time:.10g}")
    out.extend(format_rows(data, precision))
    return "\n".join(out) + "\n"


def rounded_digits(values: Array, precision: int) -> tuple[Array, Array] | None:
    """The digits printf's ``%.{precision}f`` writes for each number of ``values`` (any shape):
    (the rounded magnitude times 10**precision as whole floats, the sign bits), or None where
    the fast path does not apply (a non-finite value, a precision over 9, a number too large).

    The product with 10**precision is rounded in numpy (or in one compiled pass,
    :func:`dmin.motion.fast_digits.round_digits`); the few numbers within
    ``fast_digits.TIE`` of a rounding tie, where that product could round the other way, or
    too large for it to be exact (``fast_digits.FAST_ABS``), get Python's correctly rounded
    printf instead."""
    v = np.asarray(values, dtype=np.float64)
    if not 0 <= precision <= 9:
        return None
    if jit.ENABLED:
        flat = jit.arg(v.reshape(-1))
        q, neg, far = np.empty(flat.size), np.empty(flat.size, dtype=np.bool_), np.empty(flat.size, dtype=np.bool_)
        if fast_digits.round_digits(flat, precision, q, neg, far) < 0:
            return None
        slow = np.flatnonzero(far)
        mags = np.abs(flat[slow])
        q, neg = q.reshape(v.shape), neg.reshape(v.shape)
    else:
        a = np.abs(v)
        if not (np.isfinite(v).all() and (a.size == 0 or a.max() * 10**precision < 2.0**52)):
            return None
        s = a * 10**precision
        q, neg = np.rint(s), np.signbit(v)
        slow = np.flatnonzero((np.abs(s - np.floor(s) - 0.5) < fast_digits.TIE) | (a >= fast_digits.FAST_ABS))
        mags = a.reshape(-1)[slow]
    if slow.size:
        fmt = f"%.{precision}f"
        q.reshape(-1)[slow] = [float((fmt % x).replace(".", "")) for x in mags.tolist()]
    return q, neg


def format_rows(values: Array, precision: int = 6) -> list[str]:
    """Rows of fixed-point numbers joined by single spaces, (R, C) -> R strings: the same text
    as ``" ".join(["%.6f"] * C) % tuple(row)`` (tested to the character, "-0.000000" included).

    Writing frames is most of the cost of a BVH answer, and Python's % formatting of every
    number is slow (docs/benchmarks.md, "BVH parsing"). Here the digits are built with numpy integer arithmetic for a whole block at once;
    the few numbers that fall within ``fast_digits.TIE`` of a rounding tie (where the product with
    10**precision could round the other way) or are too large for that product to be exact
    are formatted by Python instead, so the result is always printf's."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2:
        raise ValueError(f"values must be (rows, columns), got {v.shape}")
    rows, cols = v.shape
    if rows == 0:
        return []
    if cols == 0:
        return [""] * rows
    digits = rounded_digits(v, precision)
    if digits is None:
        row = " ".join([f"%.{precision}f"] * cols)
        return [row % tuple(r) for r in v.tolist()]
    q, neg = digits
    scale = 10**precision
    if jit.ENABLED:
        out = np.empty(rows * (cols * (precision + 22) + 1), dtype=np.uint8)
        n = fast_digits.spell(jit.arg(q), jit.arg(neg, np.bool_), precision, out)
        return out[:n].tobytes().decode("ascii").split("\n")[:rows]
    # Integer digits: numpy divides integer arrays by a scalar with multiply-shift (libdivide),
    # cheaper than float floor division, and cheaper still on int32 (docs/benchmarks.md).
    qi = q.astype(np.int64)
    ip = qi // scale
    fp = (qi - ip * scale).astype(np.int32)
    top = int(ip.max())
    most = len(str(top))  # integer digits of the longest number
    ip = ip.astype(np.int32) if top < 2**31 else ip
    nd = np.ones(ip.shape, dtype=np.int64)  # integer digits
    for k in range(1, most):
        nd += ip >= 10**k
    width = 1 + most + (precision + 1 if precision else 0) + 1  # sign, digits, point, separator
    chars = np.zeros((width, rows, cols), dtype=np.uint8)  # by position: contiguous writes; 0: none
    end = width - 1
    # Digit k of n: n // 10**k - 10 (n // 10**(k + 1)), peeled off one division at a time.
    low = fp
    for k in range(precision):
        high = low // 10
        chars[end - 1 - k] = low - high * 10 + 48
        low = high
    point = end - 1 - precision
    if precision:
        chars[point] = 46
    first = point - 1 if precision else end - 1  # the units digit
    low = ip
    for k in range(most):
        high = low // 10
        digit = low - high * 10 + 48
        chars[first - k] = digit if k == 0 else np.where(k < nd, digit, 0)
        low = high
    r, c = np.nonzero(np.signbit(v))
    chars[first - nd[r, c], r, c] = 45
    chars[end] = 32
    chars[end, :, -1] = 10
    buf = np.ascontiguousarray(chars.transpose(1, 2, 0)).reshape(-1)
    return buf[buf != 0].tobytes().decode("ascii").split("\n")[:rows]
