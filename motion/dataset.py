"""The training-data cache: every BVH of one or more folders parsed once into one ``.npz``.

``dmin data prepare --src [NAME=]DIR [--src [NAME=]DIR ...] --out FILE.npz`` writes (np.savez,
uncompressed, floats float32):

* ``names`` (J,) str, ``parents`` (J,) int64, ``offsets`` (J, 3), ``channels`` (J,) str (each
  joint's channel names joined with spaces), ``frame_time`` () -- the model's skeleton: that of
  the first readable file of the first source (sorted by name). Offsets of later files may
  differ slightly (other actors); ``lpos`` holds each clip's own local positions, so FK never
  needs ``offsets`` for joints with position channels.
* ``lrot`` (N, J, 4) local unit quaternions (w, x, y, z), sign-unrolled per clip; ``lpos``
  (N, J, 3) local positions (position channels, which replace the OFFSET); all frames of all
  clips concatenated in clip order (sources in command-line order, files sorted by name).
* ``clip_start`` (C,) int64, ``clip_len`` (C,) int64, ``clip_name`` (C,) str (file stem),
  ``take_id`` (C,) int64, ``split`` (C,) int8, ``skipped`` (K,) str (stems of skipped files).
* ``source`` (C,) str: the name of the clip's source; ``group`` (C,) str: the unit the split
  was made by, ``SOURCE:KEY`` (no group has clips in two splits); ``present`` (C, J) bool: which
  model joints the clip really has (False where the rig mapping had to invent one, e.g. toes);
  ``retargeted`` (C,) bool: the clip went through :func:`motion.rig.retarget_clip`;
  ``heldout`` (C,) str: the held-out group of a clip of split 3, ``""`` otherwise.

Clips of the model's skeleton (same joint names and parents) at its frame time go in unchanged:
a prepare of the Bandai folder alone writes the same arrays as before the multi-source cache,
plus the new ones. Every other clip is brought to the model's skeleton, units and frame rate by
``motion.rig.retarget_clip``; a clip it refuses (not a humanoid) is skipped.

Splits (0 train, 1 validation, 2 test, 3 held-out), by the file name:

* Bandai ``dataset-2_{content}_{style}_{id}`` and any other name ending in a take number: by
  take id, ``take_id % 10 == 0`` -> test, ``== 5`` -> validation, else train
  (``dataset-2_walk_normal_010.bvh`` is a test clip). Group ``take-ID``.
* ReActIdle ``NNN_acted`` / ``NNN_genuine``: by performer NNN (one performer is in both files).
* CMU ``salsa_NN``: by dance, (NN - 1) % 15 + 1 (01-15 and 16-30 are the two partners of the
  same dances); ``martial_NN``, ``indian_NN``: by take NN.
* For these grouped (small) sources, group number g: ``g % 10 in {0, 5}`` -> test,
  ``g % 10 == 3`` -> validation, else train; every source then has test and validation clips.

Held out (split 3, ``heldout`` names the group): ``--hold-out-content C`` moves every clip of
Bandai content C (all its styles and takes, whatever their split) to group ``content:C``;
``--hold-out-source S`` moves every clip of source S to group ``source:S``. Training never
sees them; ``dmin evaluate`` reports on each group.

Files that fail to parse, whose name gives no split, that the rig mapping refuses, or (without
``motion.rig``) whose skeleton or frame time differs from the model's, are logged with
``logging.warning`` and listed in ``skipped``.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from multiprocessing import Pool
from pathlib import Path
from typing import Any

import numpy as np
from dmin.motion import quat
from dmin.motion.bvh import BVHError, read_bvh
from dmin.motion.clip import Motion

Array = np.ndarray

log = logging.getLogger(__name__)

TRAIN, VALIDATION, TEST, HELDOUT = 0, 1, 2, 3
SPLIT_NAMES = {TRAIN: "train", VALIDATION: "validation", TEST: "test", HELDOUT: "held-out"}
_TAKE = re.compile(r"(\d+)$")
_IDLE = re.compile(r"^(\d+)_(acted|genuine)$")
_CMU = re.compile(r"^(salsa|martial|indian)_(\d+)$")
_BANDAI = re.compile(r"^dataset-2_([^_]+)_([^_]+)_(\d+)$")
SALSA_DANCES = 15


def take_id(stem: str) -> int | None:
    """The trailing number of a file stem, or None."""
    m = _TAKE.search(stem)
    return int(m.group(1)) if m else None


def split_of(take: int) -> int:
    """0 train, 1 validation (take % 10 == 5), 2 test (take % 10 == 0)."""
    r = take % 10
    return TEST if r == 0 else VALIDATION if r == 5 else TRAIN


def group_split(g: int) -> int:
    """The split of group number g of a small grouped source: g % 10 in {0, 5} -> test (two in
    ten, so that a source of a dozen groups still has test clips), 3 -> validation."""
    r = g % 10
    return TEST if r in (0, 5) else VALIDATION if r == 3 else TRAIN


@dataclass(frozen=True)
class ClipKey:
    """What a file name says: take (stored as ``take_id``), group (the leak unit), split."""

    take: int
    group: str
    split: int


def clip_key(stem: str) -> ClipKey | None:
    """The take, group and split of a file stem (module docstring), or None without a number."""
    m = _IDLE.match(stem)
    if m:
        n = int(m.group(1))
        return ClipKey(n, f"performer-{n:03d}", group_split(n))
    m = _CMU.match(stem)
    if m:
        kind, n = m.group(1), int(m.group(2))
        g = (n - 1) % SALSA_DANCES + 1 if kind == "salsa" else n
        return ClipKey(n, f"{kind}-{g:02d}", group_split(g))
    t = take_id(stem)
    if t is None:
        return None
    return ClipKey(t, f"take-{t:03d}", split_of(t))


def content_of(stem: str) -> str | None:
    """The content of a Bandai file stem (``dataset-2_wave-left-hand_active_011`` ->
    ``wave-left-hand``), None for other names."""
    m = _BANDAI.match(stem)
    return m.group(1) if m else None


@dataclass
class Cache:
    """The loaded cache. Arrays as in the module docstring; string arrays become lists.

    Caches written before the multi-source fields load with one source ``"default"``, every
    joint present and nothing held out."""

    names: list[str]
    parents: Array
    offsets: Array
    channels: list[str]
    frame_time: float
    lrot: Array
    lpos: Array
    clip_start: Array
    clip_len: Array
    clip_name: list[str]
    take_id: Array
    split: Array
    skipped: list[str]
    source: list[str] = field(default_factory=list)
    group: list[str] = field(default_factory=list)
    present: Array = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))
    retargeted: Array = field(default_factory=lambda: np.zeros(0, dtype=bool))
    heldout: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        c = len(self.clip_name)
        if not self.source:
            self.source = ["default"] * c
        if not self.group:
            self.group = [f"{s}:{n}" for s, n in zip(self.source, self.clip_name, strict=True)]
        if self.present.shape != (c, len(self.names)):
            self.present = np.ones((c, len(self.names)), dtype=bool)
        if self.retargeted.shape != (c,):
            self.retargeted = np.zeros(c, dtype=bool)
        if not self.heldout:
            self.heldout = [""] * c

    @property
    def num_clips(self) -> int:
        return len(self.clip_name)

    @property
    def sources(self) -> list[str]:
        """Source names in order of first appearance."""
        return list(dict.fromkeys(self.source))

    @property
    def heldout_groups(self) -> list[str]:
        """Held-out group names in order of first appearance."""
        return [g for g in dict.fromkeys(self.heldout) if g]

    def clip(self, i: int) -> tuple[Array, Array]:
        """Clip i's (lrot (F, J, 4), lpos (F, J, 3)), views into the cache."""
        s, n = int(self.clip_start[i]), int(self.clip_len[i])
        return self.lrot[s : s + n], self.lpos[s : s + n]

    def clips_in(self, split: int) -> Array:
        """Indices of the clips in a split (TRAIN, VALIDATION, TEST or HELDOUT)."""
        return np.flatnonzero(self.split == split)

    def source_mask(self, name: str) -> Array:
        """(C,) bool: the clips of source ``name``."""
        return np.array([s == name for s in self.source], dtype=bool)

    def heldout_mask(self, group: str) -> Array:
        """(C,) bool: the clips of held-out group ``group``."""
        return np.array([h == group for h in self.heldout], dtype=bool)

    def motion(self, i: int) -> Motion:
        """Clip i as a float64 :class:`Motion` (with the cache's skeleton and channel layout)."""
        lrot, lpos = self.clip(i)
        return Motion(
            names=list(self.names),
            parents=self.parents.copy(),
            offsets=self.offsets.astype(np.float64),
            lrot=lrot.astype(np.float64),
            lpos=lpos.astype(np.float64),
            frame_time=self.frame_time,
            channels=[tuple(c.split()) for c in self.channels],
        )


def load_cache(path: str | os.PathLike[str]) -> Cache:
    """Read a cache written by :func:`prepare` (also one without the multi-source fields)."""
    with np.load(path, allow_pickle=False) as z:
        files = set(z.files)
        extra: dict[str, Any] = {}
        for k in ("source", "group", "heldout"):
            if k in files:
                extra[k] = [str(s) for s in z[k]]
        for k in ("present", "retargeted"):
            if k in files:
                extra[k] = z[k].astype(bool)
        return Cache(
            names=[str(s) for s in z["names"]],
            parents=z["parents"].astype(np.int64),
            offsets=z["offsets"],
            channels=[str(s) for s in z["channels"]],
            frame_time=float(z["frame_time"]),
            lrot=z["lrot"],
            lpos=z["lpos"],
            clip_start=z["clip_start"],
            clip_len=z["clip_len"],
            clip_name=[str(s) for s in z["clip_name"]],
            take_id=z["take_id"],
            split=z["split"],
            skipped=[str(s) for s in z["skipped"]],
            **extra,
        )


# ---------------------------------------------------------------------------- sources


@dataclass(frozen=True)
class Source:
    """A folder of BVH files with a name (recorded per clip)."""

    name: str
    path: Path

    @classmethod
    def parse(cls, spec: str | os.PathLike[str]) -> Source:
        """``NAME=DIR`` or ``DIR``; a bare ``DIR`` is named after the folder (its parent's name
        when the folder is called ``data``, as in the unpacked datasets), lower case."""
        text = str(spec)
        name, sep, path = text.partition("=")
        if sep and name and "/" not in name and os.sep not in name:
            return cls(name, Path(path))
        p = Path(text)
        base = p.resolve().parent.name if p.name == "data" else p.name
        return cls(base.lower() or "default", p)


# Set in each worker (and in the main process) so that a task is just a path.
_REF: dict[str, Any] = {}


def _init_worker(names: list[str], parents: list[int], frame_time: float, layout_json: str) -> None:
    _REF.update(names=names, parents=parents, frame_time=frame_time, layout_json=layout_json)


def _load(task: tuple[str, bool]) -> tuple[str, Array | None, Array | None, Array | None, str]:
    """Worker: (stem, lrot, lpos, present (None: all joints, the clip went in unchanged),
    error message) of (path, retarget even the model's own skeleton). Arrays float32."""
    path, force = task
    stem = Path(path).stem
    try:
        m = read_bvh(path)
    except (BVHError, OSError) as exc:
        return stem, None, None, None, str(exc)
    same_rig = m.names == _REF["names"] and [int(p) for p in m.parents] == _REF["parents"]
    if same_rig and abs(m.frame_time - _REF["frame_time"]) <= 1e-6 and not force:
        # float32 before pickling back halves the traffic between processes.
        return stem, m.lrot.astype(np.float32), m.lpos.astype(np.float32), None, ""
    from dmin.motion.image import Layout
    from dmin.motion.rig import RigError, retarget_clip

    layout = Layout.from_json(_REF["layout_json"])
    try:
        lrot, lpos, present = retarget_clip(m, layout, fps=1.0 / _REF["frame_time"])
    except RigError as exc:
        return stem, None, None, None, f"rig mapping: {exc}"
    lrot = quat.unroll(np.asarray(lrot, dtype=np.float64), axis=0)
    return stem, lrot.astype(np.float32), np.asarray(lpos, dtype=np.float32), np.asarray(present, dtype=bool), ""


def _reference(files: list[str]) -> tuple[Motion, int]:
    """The model's skeleton: the first file (in name order) that parses and names a split."""
    for k, path in enumerate(files):
        try:
            m = read_bvh(path)
        except (BVHError, OSError):
            continue
        if clip_key(Path(path).stem) is not None:
            return m, k
    raise ValueError(f"no readable BVH with a take number in {Path(files[0]).parent}")


def prepare(
    src: str | os.PathLike[str] | Sequence[str | os.PathLike[str] | Source],
    out: str | os.PathLike[str],
    workers: int = 2,
    progress: bool = True,
    hold_out_contents: Sequence[str] = (),
    hold_out_sources: Sequence[str] = (),
    retarget_sources: Sequence[str] = (),
) -> dict[str, Any]:
    """Parse every ``*.bvh`` of each source (sorted by name) into the cache ``out``.

    ``src``: one folder, or several (each a :class:`Source`, ``NAME=DIR`` or ``DIR``).
    ``retarget_sources``: sources whose clips go through the rig mapping even when they are the
    model's own skeleton: the network then also learns the poses that the service's mapping
    makes of a foreign rig (its twist about each bone is the neutral pose's).
    Returns counts: clips, frames, skipped, train, validation, test, held_out, and per_source
    ({name: {clips, frames, retargeted, train, validation, test, held_out}}).
    """
    from tqdm import tqdm

    specs = [src] if isinstance(src, str | os.PathLike) else list(src)
    sources = [s if isinstance(s, Source) else Source.parse(s) for s in specs]
    if len({s.name for s in sources}) != len(sources):
        raise ValueError(f"two sources share a name: {[s.name for s in sources]}")
    unknown = (set(hold_out_sources) | set(retarget_sources)) - {s.name for s in sources}
    if unknown:
        raise ValueError(f"--hold-out-source / --retarget names no source: {sorted(unknown)}")
    tasks: list[tuple[int, str]] = []
    for k, s in enumerate(sources):
        files = sorted(str(p) for p in s.path.glob("*.bvh"))
        if not files:
            raise FileNotFoundError(f"no .bvh files in {s.path}")
        tasks.extend((k, f) for f in files)
    ref, _ = _reference([f for k, f in tasks if k == 0])
    from dmin.motion.image import Layout

    layout = Layout.from_skeleton(ref.names, ref.parents, ref.offsets)
    init = (list(ref.names), [int(p) for p in ref.parents], float(ref.frame_time), layout.to_json())
    _init_worker(*init)
    paths = [(f, sources[k].name in set(retarget_sources)) for k, f in tasks]

    def results() -> Iterator[tuple[str, Array | None, Array | None, Array | None, str]]:
        if workers <= 1:
            yield from map(_load, paths)
        else:
            with Pool(workers, initializer=_init_worker, initargs=init) as pool:
                # Ordered imap keeps the cache in file-name order; chunks amortise the IPC.
                yield from pool.imap(_load, paths, chunksize=8)

    J = len(ref.names)
    lrots: list[Array] = []
    lposs: list[Array] = []
    names: list[str] = []
    keys: list[ClipKey] = []
    srcs: list[str] = []
    presents: list[Array] = []
    retargeted: list[bool] = []
    skipped: list[str] = []
    it = tqdm(results(), total=len(paths), desc="reading BVH", unit="file", disable=not progress)
    for (k, _), (stem, lrot, lpos, present, err) in zip(tasks, it, strict=True):
        if lrot is None or lpos is None:
            log.warning("skipping %s: %s", stem, err)
            skipped.append(stem)
            continue
        key = clip_key(stem)
        if key is None:
            log.warning("skipping %s: no take number in the name", stem)
            skipped.append(stem)
            continue
        lrots.append(lrot)
        lposs.append(lpos)
        names.append(stem)
        keys.append(key)
        srcs.append(sources[k].name)
        presents.append(np.ones(J, dtype=bool) if present is None else present)
        retargeted.append(present is not None)

    split = np.array([c.split for c in keys], dtype=np.int8)
    heldout = [""] * len(names)
    hold_c, hold_s = set(hold_out_contents), set(hold_out_sources)
    seen: set[str] = set()
    for i, (stem, src_name) in enumerate(zip(names, srcs, strict=True)):
        content = content_of(stem)
        if src_name in hold_s:
            heldout[i] = f"source:{src_name}"
        elif content in hold_c:
            heldout[i] = f"content:{content}"
            seen.add(content)
        if heldout[i]:
            split[i] = HELDOUT
    if hold_c - seen:
        raise ValueError(f"--hold-out-content names no clip's content: {sorted(hold_c - seen)}")

    lens = np.array([len(x) for x in lrots], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    with open(out, "wb") as f:  # a file object, so that np.savez does not append ".npz"
        np.savez(
            f,
            names=np.array(ref.names, dtype=str),
            parents=np.asarray(ref.parents, dtype=np.int64),
            offsets=ref.offsets.astype(np.float32),
            channels=np.array([" ".join(c) for c in ref.channels], dtype=str),
            frame_time=np.float32(ref.frame_time),
            lrot=np.concatenate(lrots).astype(np.float32, copy=False),
            lpos=np.concatenate(lposs).astype(np.float32, copy=False),
            clip_start=starts,
            clip_len=lens,
            clip_name=np.array(names, dtype=str),
            take_id=np.array([c.take for c in keys], dtype=np.int64),
            split=split,
            skipped=np.array(skipped, dtype=str).reshape(-1),
            source=np.array(srcs, dtype=str),
            group=np.array([f"{s}:{c.group}" for s, c in zip(srcs, keys, strict=True)], dtype=str),
            present=np.stack(presents).reshape(len(names), J),
            retargeted=np.array(retargeted, dtype=bool),
            heldout=np.array(heldout, dtype=str),
        )

    def counts(sel: Array) -> dict[str, int]:
        return {
            "clips": int(sel.sum()),
            "frames": int(lens[sel].sum()),
            "train": int((split[sel] == TRAIN).sum()),
            "validation": int((split[sel] == VALIDATION).sum()),
            "test": int((split[sel] == TEST).sum()),
            "held_out": int((split[sel] == HELDOUT).sum()),
        }

    src_arr = np.array(srcs, dtype=object)
    per_source = {}
    for source in sources:
        sel = src_arr == source.name
        per_source[source.name] = {**counts(sel), "retargeted": int(np.asarray(retargeted, dtype=bool)[sel].sum())}
    return {**counts(np.ones(len(names), dtype=bool)), "skipped": len(skipped), "per_source": per_source}


def _cmd_prepare(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    counts = prepare(
        args.src, args.out, workers=args.workers, progress=not args.no_progress,
        hold_out_contents=_names(args.hold_out_content), hold_out_sources=_names(args.hold_out_source),
        retarget_sources=_names(args.retarget),
    )  # fmt: skip
    log.info(
        "wrote %s: %d clips, %d frames (train %d, validation %d, test %d, held out %d), %d skipped, %.1f s",
        args.out, counts["clips"], counts["frames"], counts["train"], counts["validation"],
        counts["test"], counts["held_out"], counts["skipped"], time.perf_counter() - t0,
    )  # fmt: skip
    for name, c in counts["per_source"].items():
        log.info(
            "  %s: %d clips (%d retargeted), %d frames; train %d, validation %d, test %d, held out %d",
            name, c["clips"], c["retargeted"], c["frames"], c["train"], c["validation"], c["test"], c["held_out"],
        )  # fmt: skip
    return 0


def _names(values: list[str] | None) -> list[str]:
    """Repeated and comma-separated flag values -> one list."""
    return [v.strip() for arg in values or [] for v in arg.split(",") if v.strip()]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``dmin data prepare``."""
    data = subparsers.add_parser("data", help="training data")
    sub = data.add_subparsers(dest="data_command", required=True)
    p = sub.add_parser("prepare", help="parse folders of BVH files (any humanoid rig) into one .npz cache")
    p.add_argument(
        "--src", required=True, action="append",
        help="[NAME=]DIR, a folder of .bvh files; repeat for several sources (the first one's skeleton is the model's)",
    )  # fmt: skip
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument(
        "--hold-out-content", action="append", metavar="CONTENT",
        help="Bandai content(s) to hold out of train/validation (e.g. wave-left-hand); repeat or comma-separate",
    )  # fmt: skip
    p.add_argument(
        "--hold-out-source", action="append", metavar="NAME",
        help="source(s) to hold out whole (their clips go to the held-out split); repeat or comma-separate",
    )  # fmt: skip
    p.add_argument(
        "--retarget", action="append", metavar="NAME",
        help="source(s) sent through the rig mapping even on the model's own skeleton (a second, "
        "retargeted copy of the model's data: NAME=DIR with the same folder); repeat or comma-separate",
    )  # fmt: skip
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="parser processes (default 2)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_prepare)
