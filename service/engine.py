"""The onnxruntime side: the two sessions, their metadata, and timed forward passes.

Sessions are created once (in the app's lifespan, or once per CLI call) and shared by every
request: ``InferenceSession.run`` is thread-safe and releases the GIL, so requests run it from
the threadpool concurrently. An Engine owns thread pools (``batch_threads`` > 1): whoever
creates one closes it, with :meth:`Engine.close` or ``with Engine(...) as engine:``.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from dmin.motion.image import AIN_CLASSES, MASK_CHANNELS, Layout

log = logging.getLogger(__name__)

Array = np.ndarray

DEFAULT_FPS = 30.0
SPLIT_BATCH = 8  # explicit batches from this size are split across threads


class ModelLoadError(RuntimeError):
    """An ONNX file is missing, unreadable or lacks the metadata the service needs."""


def session(path: Path, intra: int, inter: int) -> Any:
    import onnxruntime as ort  # heavy; only when a model is actually loaded

    if not path.is_file():
        raise ModelLoadError(
            f"model file not found: {path} (point DMIN_GENERATOR_PATH / DMIN_AIN_PATH at an export of `dmin export`)"
        )
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    if intra:
        so.intra_op_num_threads = intra
    if inter:
        so.inter_op_num_threads = inter
    # Spinning threads burn the cores that concurrent requests need.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types
        raise ModelLoadError(f"cannot load {path}: {exc}") from exc


def _meta(session: Any) -> dict[str, str]:
    return dict(session.get_modelmeta().custom_metadata_map)


def _json_meta(meta: dict[str, str], key: str) -> Any:
    raw = meta.get(key)
    if raw is None:
        return None
    try:
        return json.loads(raw)
    except ValueError:
        return raw


def tangent_frames(config: Any) -> float:
    """The Hermite base's tangent frames of a generator from its ``dmin.config`` metadata (its
    ``GeneratorConfig.tangent_frames``; 0: the linear fill, also for a model without it)."""
    model_cfg = config.get("model", {}) if isinstance(config, dict) else {}
    return float(model_cfg.get("tangent_frames", 0.0) or 0.0)


def _find_fps(*dicts: Any) -> float | None:
    """The training frame rate, wherever the export put it (fps or frame_time, maybe nested)."""
    for d in dicts:
        if not isinstance(d, dict):
            continue
        for key in ("fps", "frame_rate"):
            if isinstance(d.get(key), int | float) and d[key] > 0:
                return float(d[key])
        if isinstance(d.get("frame_time"), int | float) and d["frame_time"] > 0:
            return 1.0 / float(d["frame_time"])
        for v in d.values():
            if isinstance(v, dict):
                found = _find_fps(v)
                if found:
                    return found
    return None


def _io(session: Any) -> dict[str, Any]:
    return {
        "inputs": [{"name": i.name, "shape": list(i.shape), "type": i.type} for i in session.get_inputs()],
        "outputs": [{"name": o.name, "shape": list(o.shape), "type": o.type} for o in session.get_outputs()],
    }


@dataclass
class Engine:
    generator_path: Path
    ain_path: Path
    intra_threads: int = 1
    inter_threads: int = 1
    # Explicit batches (POST /interpolate/batch) are one long call that has the machine to
    # itself: their forward pass runs as this many chunks in parallel threads on the same
    # session (onnxruntime's own intra-op threads do not split these small convolutions; the
    # chunks do, bit for bit the same result). 1: off; 0: one per core.
    batch_threads: int = 1
    on_generator: Any = None  # callable(seconds, batch) -> None, for the metrics histogram
    on_ain: Any = None
    layout: Layout = field(init=False)
    classes: list[int] = field(init=False)
    fps: float = field(init=False)
    tangent_frames: float = field(init=False)
    metadata: dict[str, Any] = field(init=False)

    def __post_init__(self) -> None:
        t0 = time.perf_counter()
        self.generator_path = Path(self.generator_path)
        self.ain_path = Path(self.ain_path)
        self._gen = session(self.generator_path, self.intra_threads, self.inter_threads)
        self._split = self.batch_threads or (os.cpu_count() or 1)
        self._pool: ThreadPoolExecutor | None = None
        # One thread for forward passes that overlap the caller's own work (:meth:`submit`).
        self._background: ThreadPoolExecutor | None = None
        if self._split > 1:
            self._pool = ThreadPoolExecutor(self._split, thread_name_prefix="dmin-batch")
            self._background = ThreadPoolExecutor(1, thread_name_prefix="dmin-forward")
        self._ain = session(self.ain_path, self.intra_threads, self.inter_threads)
        gmeta, ameta = _meta(self._gen), _meta(self._ain)
        if "dmin.layout" not in gmeta:
            raise ModelLoadError(f"{self.generator_path} has no dmin.layout metadata")
        self.layout = Layout.from_json(gmeta["dmin.layout"])
        if "dmin.layout" in ameta:
            ain_layout = Layout.from_json(ameta["dmin.layout"])
            if ain_layout.names != self.layout.names or ain_layout.parents != self.layout.parents:
                raise ModelLoadError("the AIN and the generator were exported for different skeletons")
        classes = _json_meta(ameta, "dmin.classes") or list(AIN_CLASSES)
        self.classes = [int(c) for c in classes]
        config = _json_meta(gmeta, "dmin.config")
        layout_d = _json_meta(gmeta, "dmin.layout")
        self.fps = _find_fps(layout_d, config, _json_meta(ameta, "dmin.config")) or DEFAULT_FPS
        # The base the generator corrects: what the still-pair blend falls back to (service.inplace).
        self.tangent_frames = tangent_frames(config)
        self._gen_in = [i.name for i in self._gen.get_inputs()]
        self._gen_out = self._gen.get_outputs()[0].name
        # 3: the model reads inner keys and a root path (motion.image's mask); 2: an older model.
        width = self._gen.get_inputs()[1].shape[-1]
        self.mask_channels = int(width) if isinstance(width, int) else 2
        self._ain_in = self._ain.get_inputs()[0].name
        self._ain_out = self._ain.get_outputs()[0].name
        self.metadata = {
            "generator": {
                "path": str(self.generator_path),
                **_io(self._gen),
                "metadata": {k: _json_meta(gmeta, k) for k in sorted(gmeta)},
            },
            "ain": {
                "path": str(self.ain_path),
                **_io(self._ain),
                "metadata": {k: _json_meta(ameta, k) for k in sorted(ameta)},
            },
        }
        self._warm = threading.Event()
        log.info(
            "models loaded in %.0f ms: %d joints, D=%d, classes %s, %.3g fps",
            1000 * (time.perf_counter() - t0),
            self.layout.num_joints,
            self.layout.width,
            self.classes,
            self.fps,
        )

    def close(self) -> None:
        """Shut the thread pools down, after the forward passes they are running. Idempotent; a
        closed engine still runs whole (unsplit) forward passes, e.g. a warm-up that outlives
        the server's shutdown."""
        pools = [p for p in (self._pool, self._background) if p is not None]
        self._pool = self._background = None
        for p in pools:
            p.shutdown(wait=True)

    def __enter__(self) -> Engine:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def max_gap(self) -> int:
        return int(self.layout.max_gap)

    @property
    def ready(self) -> bool:
        return self._warm.is_set()

    def generate(self, canvas: Array, mask: Array, split: bool = False) -> Array:
        """canvas (B, T, D), mask (B, T, 3) float32 (:func:`dmin.motion.image.place`) -> (B, T, D).
        ``split``: an explicit batch, run as parallel chunks when it is big enough
        (``batch_threads``). A model of fewer mask channels gets the first ones."""
        t0 = time.perf_counter()
        canvas = np.ascontiguousarray(canvas, dtype=np.float32)
        mask = np.ascontiguousarray(mask[..., : self.mask_channels], dtype=np.float32)
        pool = self._pool
        if split and pool is not None and len(canvas) >= SPLIT_BATCH:
            parts = np.array_split(np.arange(len(canvas)), self._split)
            runs = [pool.submit(self._run_generator, canvas[p], mask[p]) for p in parts]
            out = np.concatenate([r.result() for r in runs])
        else:
            out = self._run_generator(canvas, mask)
        if self.on_generator is not None:
            self.on_generator(time.perf_counter() - t0, len(canvas))
        return out

    @property
    def can_overlap(self) -> bool:
        """Whether :meth:`submit` runs beside the caller (more than one core for batches)."""
        return self._background is not None

    def submit(self, canvas: Array, mask: Array) -> Future[tuple[Array, float]]:
        """:meth:`generate` in a background thread -> (output, seconds it took). onnxruntime
        releases the GIL, so the caller's Python work runs meanwhile on another core."""
        background = self._background
        assert background is not None, "submit needs batch_threads != 1 and an open engine"

        def run() -> tuple[Array, float]:
            t = time.perf_counter()
            out = self.generate(canvas, mask)
            return out, time.perf_counter() - t

        return background.submit(run)

    def _run_generator(self, canvas: Array, mask: Array) -> Array:
        return self._gen.run([self._gen_out], {self._gen_in[0]: canvas, self._gen_in[1]: mask})[0]

    def predict(self, context: Array) -> Array:
        """context (B, 2C, D) -> probabilities (B, K)."""
        t0 = time.perf_counter()
        out = self._ain.run([self._ain_out], {self._ain_in: np.ascontiguousarray(context, dtype=np.float32)})[
            0
        ]
        if self.on_ain is not None:
            self.on_ain(time.perf_counter() - t0)
        return out

    def warm_up(self) -> None:
        """One forward pass of each model on a neutral canvas, so that the first request does not
        pay for onnxruntime's lazy initialisation; /ready reports True after it."""
        lay = self.layout
        d = lay.width
        canvas = np.zeros((1, lay.canvas, d), dtype=np.float32)
        canvas[..., 0 : 4 * lay.num_joints : 4] = 1.0  # identity quaternions
        mask = np.zeros((1, lay.canvas, MASK_CHANNELS), dtype=np.float32)
        mid = lay.canvas // 2
        mask[0, mid - 15 : mid + 15, 0] = 1.0
        mask[0, mid - 25 : mid - 15, 1] = 1.0
        mask[0, mid + 15 : mid + 25, 1] = 1.0
        out = self.generate(canvas, mask)
        probs = self.predict(canvas[:, : 2 * lay.context])
        if not np.all(np.isfinite(out)) or not np.all(np.isfinite(probs)):
            raise ModelLoadError("warm-up inference produced non-finite values")
        self._warm.set()
