"""The training-data cache: every BVH of a folder parsed once into one ``.npz``.

``dmin data prepare --src DIR --out FILE.npz`` writes (np.savez, uncompressed, floats float32):

* ``names`` (J,) str, ``parents`` (J,) int64, ``offsets`` (J, 3), ``channels`` (J,) str (each
  joint's channel names joined with spaces), ``frame_time`` () -- the skeleton of the first file
  (sorted by name). Offsets of later files may differ slightly (other actors); ``lpos`` holds each
  clip's own local positions, so FK never needs ``offsets`` for joints with position channels.
* ``lrot`` (N, J, 4) local unit quaternions (w, x, y, z), sign-unrolled per clip; ``lpos``
  (N, J, 3) local positions (position channels, which replace the OFFSET); all frames of all
  clips concatenated in clip order.
* ``clip_start`` (C,) int64, ``clip_len`` (C,) int64, ``clip_name`` (C,) str (file stem),
  ``take_id`` (C,) int64, ``split`` (C,) int8, ``skipped`` (K,) str (stems of skipped files).

Split, by take id (the trailing number of the file name, ``dataset-2_walk_normal_010`` -> 10):
``take_id % 10 == 0`` -> 2 (test), ``== 5`` -> 1 (validation), anything else -> 0 (train). So
``dataset-2_walk_normal_010.bvh`` is a test clip. Splitting by take rather than by frame keeps
every frame of a performance on one side.

Files whose skeleton (joint names and parents) differs from the first file's, that fail to
parse, that have no trailing take number, or that have another frame time, are logged with
``logging.warning`` and listed in ``skipped``.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import time
from dataclasses import dataclass
from multiprocessing import Pool
from pathlib import Path

import numpy as np
from dmin.motion.bvh import BVHError, read_bvh_file
from dmin.motion.clip import Motion

Array = np.ndarray

log = logging.getLogger(__name__)

TRAIN, VALIDATION, TEST = 0, 1, 2
_TAKE = re.compile(r"(\d+)$")


def take_id(stem: str) -> int | None:
    """The trailing number of a file stem, or None."""
    m = _TAKE.search(stem)
    return int(m.group(1)) if m else None


def split_of(take: int) -> int:
    """0 train, 1 validation (take % 10 == 5), 2 test (take % 10 == 0)."""
    r = take % 10
    return TEST if r == 0 else VALIDATION if r == 5 else TRAIN


@dataclass
class Cache:
    """The loaded cache. Arrays as in the module docstring; string arrays become lists."""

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

    @property
    def num_clips(self) -> int:
        return len(self.clip_name)

    def clip(self, i: int) -> tuple[Array, Array]:
        """Clip i's (lrot (F, J, 4), lpos (F, J, 3)), views into the cache."""
        s, n = int(self.clip_start[i]), int(self.clip_len[i])
        return self.lrot[s : s + n], self.lpos[s : s + n]

    def clips_in(self, split: int) -> Array:
        """Indices of the clips in a split (TRAIN, VALIDATION or TEST)."""
        return np.flatnonzero(self.split == split)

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
    """Read a cache written by :func:`prepare`."""
    with np.load(path, allow_pickle=False) as z:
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
        )


def _load(path: str) -> tuple[str, Motion | None, str]:
    """Worker: (stem, motion or None, error message)."""
    stem = Path(path).stem
    try:
        m = read_bvh_file(path)
    except (BVHError, OSError) as exc:
        return stem, None, str(exc)
    # float32 before pickling back halves the traffic between processes.
    m.lrot = m.lrot.astype(np.float32)
    m.lpos = m.lpos.astype(np.float32)
    return stem, m, ""


def prepare(src: str | os.PathLike[str], out: str | os.PathLike[str], workers: int = 2, progress: bool = True) -> dict[str, int]:
    """Parse every ``*.bvh`` under ``src`` (sorted by name) into the cache ``out``.

    Returns counts: clips, frames, skipped, train, validation, test.
    """
    from tqdm import tqdm

    files = sorted(str(p) for p in Path(src).glob("*.bvh"))
    if not files:
        raise FileNotFoundError(f"no .bvh files in {src}")
    ref: Motion | None = None
    lrots: list[Array] = []
    lposs: list[Array] = []
    names: list[str] = []
    takes: list[int] = []
    skipped: list[str] = []

    def results():
        if workers <= 1:
            yield from map(_load, files)
        else:
            with Pool(workers) as pool:
                # Ordered imap keeps the cache in file-name order; chunks amortise the IPC.
                yield from pool.imap(_load, files, chunksize=8)

    for stem, m, err in tqdm(results(), total=len(files), desc="parsing BVH", unit="file", disable=not progress):
        if m is None:
            log.warning("skipping %s: %s", stem, err)
            skipped.append(stem)
            continue
        take = take_id(stem)
        if take is None:
            log.warning("skipping %s: no trailing take number in the name", stem)
            skipped.append(stem)
            continue
        if ref is None:
            ref = m
        elif m.names != ref.names or not np.array_equal(m.parents, ref.parents):
            log.warning("skipping %s: its skeleton (names, parents) differs from %s's", stem, names[0])
            skipped.append(stem)
            continue
        elif abs(m.frame_time - ref.frame_time) > 1e-6:
            log.warning("skipping %s: frame time %g differs from %g", stem, m.frame_time, ref.frame_time)
            skipped.append(stem)
            continue
        lrots.append(m.lrot)
        lposs.append(m.lpos)
        names.append(stem)
        takes.append(take)
    if ref is None:
        raise ValueError(f"no readable BVH in {src}")

    lens = np.array([len(x) for x in lrots], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
    take_arr = np.array(takes, dtype=np.int64)
    split = np.array([split_of(t) for t in takes], dtype=np.int8)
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
            take_id=take_arr,
            split=split,
            skipped=np.array(skipped, dtype=str).reshape(-1),
        )
    return {
        "clips": len(names),
        "frames": int(lens.sum()),
        "skipped": len(skipped),
        "train": int((split == TRAIN).sum()),
        "validation": int((split == VALIDATION).sum()),
        "test": int((split == TEST).sum()),
    }


def _cmd_prepare(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    counts = prepare(args.src, args.out, workers=args.workers, progress=not args.no_progress)
    log.info(
        "wrote %s: %d clips, %d frames (train %d, validation %d, test %d), %d skipped, %.1f s",
        args.out, counts["clips"], counts["frames"], counts["train"], counts["validation"],
        counts["test"], counts["skipped"], time.perf_counter() - t0,
    )
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``dmin data prepare``."""
    data = subparsers.add_parser("data", help="training data")
    sub = data.add_subparsers(dest="data_command", required=True)
    p = sub.add_parser("prepare", help="parse a folder of BVH files into one .npz cache")
    p.add_argument("--src", required=True, help="folder with the .bvh files")
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="parser processes (default 2)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_prepare)
