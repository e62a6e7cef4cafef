"""What the app holds for its lifetime: settings, metrics, the engine and the pipeline."""

from __future__ import annotations

import asyncio
import logging
import threading
from dataclasses import dataclass, field

from dmin.motion import jit
from dmin.service import memory
from dmin.service.batcher import Batcher, default_workers
from dmin.service.clips import ClipLimits, WorkBudget
from dmin.service.engine import Engine
from dmin.service.metrics import Metrics
from dmin.service.pipeline import Pipeline
from dmin.service.settings import Settings

log = logging.getLogger(__name__)


@dataclass
class ServiceState:
    settings: Settings
    metrics: Metrics = field(default_factory=Metrics)
    engine: Engine | None = None
    pipeline: Pipeline | None = None
    load_error: str | None = None
    # GET /benchmark runs one at a time so that it cannot crowd out live requests.
    benchmark_lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    warmup_thread: threading.Thread | None = None
    batcher: Batcher | None = None
    jit: bool = False  # the compiled kernels are on (dmin.motion.jit)

    def limits(self) -> ClipLimits:
        s = self.settings
        work = WorkBudget(max_work=s.max_work, max_batch_work=s.max_batch_work, max_output=s.max_output)
        return ClipLimits(max_frames=s.max_frames, max_joints=s.max_joints, max_bytes=s.max_body_bytes, work=work)

    def load(self) -> None:
        """Create the onnxruntime sessions (once) and the pipeline around them; compile the rig
        step's kernels where numba is installed and ``jit`` is on."""
        s = self.settings
        m = self.metrics
        if s.jit and s.jit_cache_seed is not None:
            jit.seed_cache(s.jit_cache_seed)
        self.jit = jit.enable() if s.jit else False
        if self.jit:
            # The kernels are loaded and no request compiles (tests/test_jit.py): the compiler's
            # code can leave the resident set (docs/benchmarks.md, "The rig step's cost").
            mb = memory.page_out(jit.COMPILER_LIBRARY) / 2**20
            log.info("compiler library paged out: %.0f MB of mappings", mb)
        else:
            jit.disable()
        self.engine = Engine(
            s.generator_path,
            s.ain_path,
            intra_threads=s.ort_intra_op_threads,
            inter_threads=s.ort_inter_op_threads,
            batch_threads=s.batch_threads,
            on_generator=lambda sec, b: m.generator.labels(m.batch_label(b)).observe(sec),
            on_ain=lambda sec: m.ain.observe(sec),
        )
        self.pipeline = Pipeline(
            self.engine,
            self.limits(),
            s.max_gap,
            on_stage=m.observe_stage,
            inplace=s.inplace_gate,
            self_check=s.self_check,
        )
        self.batcher = Batcher(
            self.pipeline,
            max_batch=s.max_micro_batch,
            workers=s.batch_workers or default_workers(s.workers),
            on_batch=m.micro_batch.observe,
        )

    def close(self) -> None:
        """Release what :meth:`load` created (the engine's thread pools)."""
        if self.engine is not None:
            self.engine.close()
        self.engine = None
        self.pipeline = None

    def warm_up(self) -> None:
        assert self.engine is not None
        try:
            self.engine.warm_up()
            log.info("warm-up done; ready")
        except Exception as exc:  # reported by /ready; the process keeps serving /health
            self.load_error = f"warm-up failed: {exc}"
            log.exception("warm-up failed")

    @property
    def ready(self) -> bool:
        return self.engine is not None and self.engine.ready and self.load_error is None
