"""BVH in and out at request speed.

Clients send the same skeleton in every request, and parsing its HIERARCHY is most of the cost
of :func:`motion.bvh.parse_bvh` on a short clip. :class:`BVHCodec` keeps an LRU of the headers
it has seen. A header it has not seen is read alone (:func:`motion.bvh.parse_hierarchy`, the
reader's own code) and cached. Then only the MOTION block is read here: by
:func:`motion.fast_rows.read_rows` when the block is spelled the common way (tested against the
plain reader), else by the reader's own block parser (:func:`motion.bvh.load_values`); the
channel layout is the reader's (:func:`motion.bvh.rows_to_pose`), so the frames are identical
(tests check it bit for bit); every frame is parsed as numbers, but
only the frames the request needs become quaternions (the transition reads 10 frames on each
side). Whenever the fast path meets anything unusual it hands the whole text to ``parse_bvh``
(so does a header that does not parse), so errors always come from the one reader.

Writing reuses the client's own header text verbatim and writes the frames as
:func:`motion.bvh.write_bvh` does (:func:`motion.bvh.pose_to_rows`, :func:`motion.bvh.format_rows`). Context frames written back (``include_context``) are the
client's own lines, verbatim.
"""

from __future__ import annotations

import re
import threading
from collections import OrderedDict
from dataclasses import dataclass, replace
from typing import cast

import numpy as np
from dmin.motion.bvh import (
    NUMBER,
    BVHError,
    BVHLimits,
    ChannelLayout,
    channel_layout,
    count,
    format_rows,
    load_values,
    parse_bvh,
    parse_hierarchy,
    pose_to_rows,
    rows_to_pose,
)
from dmin.motion.clip import Motion
from dmin.motion.fast_rows import read_rows

Array = np.ndarray

_MOTION = re.compile(r"^[ \t]*MOTION[ \t]*$", re.MULTILINE)
# ASCII digits only, as motion.bvh reads the count (``\d`` takes any Unicode digit).
_HEAD = re.compile(r"\n[ \t]*Frames[ \t]*:[ \t]*([0-9]+)[ \t]*\n[ \t]*Frame[ \t]+Time[ \t]*:[ \t]*(\S+)[ \t]*\n")


# Which frames a request needs: None for all, ("last", k) or ("first", k) for k frames,
# ("last", k, fps) for as many frames as k frames at ``fps`` span (more for a faster clip), and
# ("last", k, fps, s) for the span of s such frames where the clip holds all of it, else k's.
Keep = tuple[str, int] | tuple[str, int, float] | tuple[str, int, float, int]


@dataclass(frozen=True)
class Skeleton:
    """A parsed hierarchy: a 0-frame Motion to copy, and where its channels sit in a frame row."""

    template: Motion
    header: str  # the text before the MOTION line, verbatim (line ends normalised)
    layout: ChannelLayout

    @property
    def num_channels(self) -> int:
        return self.layout.num_channels

    def matches(self, m: Motion) -> bool:
        t = self.template
        return (
            t.names == m.names
            and t.channels == m.channels
            and np.array_equal(t.parents, m.parents)
            and np.array_equal(t.offsets, m.offsets)
        )


@dataclass
class ParsedBVH:
    """A read clip: ``motion`` holds frames [start, start + motion.num_frames) of the file's
    ``total`` frames; ``lines`` are the file's frame lines (for writing context back)."""

    motion: Motion
    skeleton: Skeleton
    total: int
    start: int
    lines: list[str] | None = None
    block: str = ""

    def frame_lines(self) -> list[str]:
        if self.lines is None:
            self.lines = self.block.split("\n")
        return self.lines


def _skeleton(m: Motion, header: str) -> Skeleton:
    template = replace(m, lrot=m.lrot[:0].copy(), lpos=m.lpos[:0].copy())
    return Skeleton(template=template, header=header, layout=channel_layout(m.channels))


def to_motions(skel: Skeleton, values: Array, frame_times: list[float]) -> list[Motion]:
    """(G, F, C) channel values of G clips of one skeleton -> G Motions, exactly as motion.bvh
    builds each, in one numpy pass for the whole group."""
    t = skel.template
    lrot, lpos = rows_to_pose(skel.layout, t.offsets, values)
    return [
        replace(
            t, names=list(t.names), channels=list(t.channels), lrot=lrot[k], lpos=lpos[k], frame_time=ft
        )
        for k, ft in enumerate(frame_times)
    ]


@dataclass
class _Pending:
    """A clip whose frames are read but not yet converted to quaternions."""

    skeleton: Skeleton
    rows: Array  # (stop - start, C)
    frame_time: float
    total: int
    start: int
    block: str


class BVHCodec:
    def __init__(self, max_skeletons: int = 32) -> None:
        self._cache: OrderedDict[str, Skeleton] = OrderedDict()
        self._lock = threading.Lock()
        self._max = max_skeletons

    # ------------------------------------------------------------------ reading
    def read(self, text: str, limits: BVHLimits, keep: Keep | None = None) -> ParsedBVH:
        """Parse BVH text. ``keep``: None for every frame, ("last", k) or ("first", k) for only
        those (the rest of the block is still checked, every number of it)."""
        out = self.read_many([(text, keep)], limits)[0]
        if isinstance(out, BVHError):
            raise out
        return out

    def read_many(
        self, jobs: list[tuple[str, Keep | None]], limits: BVHLimits
    ) -> list[ParsedBVH | BVHError]:
        """:meth:`read` for many (text, keep) pairs: each result is a ParsedBVH or the BVHError
        that clip raised. Clips of one skeleton that keep as many frames become quaternions
        together (:func:`to_motions`)."""
        out: list[ParsedBVH | BVHError | None] = [None] * len(jobs)
        pending: dict[tuple[int, int], list[tuple[int, _Pending]]] = {}
        for i, (text, keep) in enumerate(jobs):
            try:
                p = self._read_one(text, limits, keep)
            except BVHError as exc:
                out[i] = exc
                continue
            if isinstance(p, ParsedBVH):
                out[i] = p
            else:
                pending.setdefault((id(p.skeleton), len(p.rows)), []).append((i, p))
        for group in pending.values():
            skel = group[0][1].skeleton
            motions = to_motions(
                skel, np.stack([p.rows for _, p in group]), [p.frame_time for _, p in group]
            )
            for (i, p), m in zip(group, motions, strict=True):
                out[i] = ParsedBVH(m, skel, p.total, p.start, block=p.block)
        return cast(list[ParsedBVH | BVHError], out)

    def _read_one(
        self, text: str, limits: BVHLimits, keep: Keep | None
    ) -> ParsedBVH | _Pending:
        if "\r" in text:
            text = text.replace("\r\n", "\n").replace("\r", "\n")
        if text.startswith("\ufeff"):
            text = text[1:]
        if len(text) > limits.max_bytes:
            return self._slow(text, limits, None)
        at = text.find("\nMOTION\n") + 1  # the usual spelling; the regex for anything else
        if at:
            header, end = text[:at], at + len("MOTION")
        else:
            m = _MOTION.search(text)
            if m is None:
                return self._slow(text, limits, None)
            header, end = text[: m.start()], m.end()
        with self._lock:
            skel = self._cache.get(header)
            if skel is not None:
                self._cache.move_to_end(header)
        if skel is None:
            skel = self._learn(header, limits)
        if skel is None or len(skel.template.names) > limits.max_joints:
            return self._slow(text, limits, header, keep)
        fast = self._read_frames(skel, text, end, limits, keep)
        return fast if fast is not None else self._slow(text, limits, header, keep)

    def _learn(self, header: str, limits: BVHLimits) -> Skeleton | None:
        """A new header's skeleton, from the header alone: its frames then take the fast path
        like a known header's (parse_bvh converts every frame of the file, in calls that hold
        the GIL for as long as the file is long). None when parse_bvh should see the file."""
        try:
            m = parse_hierarchy(header, limits)
        except BVHError:
            return None  # parse_bvh reports it, with its line
        if not m.channels or not any(m.channels):
            return None
        skel = _skeleton(m, header)
        self._remember(header, skel)
        return skel

    def _remember(self, header: str, skel: Skeleton) -> None:
        """Keep ``skel`` for ``header``, the least recently used one out past ``max_skeletons``."""
        with self._lock:
            self._cache[header] = skel
            self._cache.move_to_end(header)
            while len(self._cache) > self._max:
                self._cache.popitem(last=False)

    def _slow(
        self, text: str, limits: BVHLimits, header: str | None, keep: Keep | None = None
    ) -> ParsedBVH:
        # Request text is content, never a path (docs/security.md).
        motion = parse_bvh(text, limits)  # raises BVHError naming the problem
        if header is None:
            m = _MOTION.search(text)
            header = text[: m.start()] if m else ""
        skel = _skeleton(motion, header)
        self._remember(header, skel)
        h = _HEAD.search(text)
        block = text[h.end() :].strip() if h else ""
        total = motion.num_frames
        start, stop = _span(total, keep, motion.frame_time)
        if (start, stop) != (0, total):
            motion = motion.slice(start, stop)
        return ParsedBVH(motion, skel, total, start, block=block)

    def _read_frames(
        self, skel: Skeleton, text: str, pos: int, limits: BVHLimits, keep: Keep | None
    ) -> _Pending | None:
        h = _HEAD.match(text, pos)
        if h is None:
            return None
        total = count(h.group(1), limits.max_frames)  # no int() of thousands of digits
        if total is None or not 0 < total <= limits.max_frames:
            return None
        # The reader's number grammar, not float()'s (which takes "0.033_3333" and "１"): any
        # other spelling is parse_bvh's to refuse, with its message.
        if not NUMBER.match(h.group(2)):
            return None
        frame_time = float(h.group(2))
        if not (np.isfinite(frame_time) and frame_time > 0):
            return None
        block = text[h.end() :].strip()
        start, stop = _span(total, keep, frame_time)
        # Every frame is read as numbers (a bad line anywhere is an error, even in frames the
        # transition does not use); anything unusual is parse_bvh's to judge and report.
        rows = read_rows(block, total, skel.num_channels, start, stop)
        if rows is None:
            values = load_values(block, total, skel.num_channels)
            if values is None:
                return None
            rows = values[start:stop]
        # Only the frames the request needs become quaternions (in read_many).
        return _Pending(skel, rows, frame_time, total, start, block)

    # ------------------------------------------------------------------ writing
    def frame_lines(self, skel: Skeleton, lrot: Array, lpos: Array, precision: int = 6) -> list[str]:
        """Frame lines of ``skel``'s channel layout for lrot (F, J, 4), lpos (F, J, 3)."""
        if len(lrot) == 0:
            return []
        return format_rows(pose_to_rows(skel.layout, lrot, lpos), precision)

    def write(self, skel: Skeleton, frame_time: float, lines: list[str]) -> str:
        head = skel.header.rstrip("\n")
        return (
            "\n".join([head, "MOTION", f"Frames: {len(lines)}", f"Frame Time: {frame_time:.10g}", *lines])
            + "\n"
        )


def keep_frames(keep: Keep, frame_time: float, total: int | None = None) -> int:
    """How many of a clip's frames ``keep`` asks for (before the clip's length bounds it);
    ``total``: the clip's frames, which a keep with a longer span checks."""
    _, k, *more = keep
    rate = float(more[0]) if more else None
    frames = _frames_at(k, rate, frame_time)
    if len(more) > 1 and total is not None:
        longer = _frames_at(int(more[1]), rate, frame_time)
        frames = longer if total >= longer else frames
    return frames


def _frames_at(k: int, rate: float | None, frame_time: float) -> int:
    if rate is not None and frame_time > 0 and 1.0 / frame_time > rate:
        # k frames at that rate span (k - 1) / rate seconds: as many of this clip's frames.
        k = int(np.ceil((k - 1) / (rate * frame_time) - 1e-3)) + 1
    return max(k, 1)


def _span(total: int, keep: Keep | None, frame_time: float) -> tuple[int, int]:
    if keep is None:
        return 0, total
    k = min(keep_frames(keep, frame_time, total), total)
    return (total - k, total) if keep[0] == "last" else (0, k)
