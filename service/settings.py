"""Service settings: one pydantic-settings class read from ``DMIN_*`` environment variables.

Every limit that protects the process from a hostile or careless client lives here, with its
default, so that docs/service.md and ``GET /model`` can show the values in force.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Annotated

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

MODELS_DIR = Path(__file__).resolve().parent / "models"
EXAMPLES_DIR = Path(__file__).resolve().parent / "examples"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="DMIN_", extra="ignore", frozen=True)

    # Models: the package ships a pair; point these at your own export to serve it instead.
    generator_path: Path = Field(MODELS_DIR / "dmin-generator.onnx", description="generator ONNX file")
    ain_path: Path = Field(MODELS_DIR / "dmin-ain.onnx", description="AIN (gap length) ONNX file")
    # One intra-op thread per session: the service gets its throughput from concurrent requests
    # (onnxruntime releases the GIL), and more threads per call only fight over the same cores.
    ort_intra_op_threads: int = Field(
        1, ge=0, le=64, description="onnxruntime intra-op threads (0: ORT default)"
    )
    ort_inter_op_threads: int = Field(
        1, ge=0, le=64, description="onnxruntime inter-op threads (0: ORT default)"
    )
    batch_threads: int = Field(
        0,
        ge=0,
        le=64,
        description="threads that run chunks of a POST /interpolate/batch forward pass (8+ items) in parallel (0: one per core; 1: off)",
    )
    warmup: bool = Field(True, description="run one inference at start-up; /ready waits for it")
    jit: bool = Field(
        True,
        description="compile (or load) the kernels with numba where it is installed (the jit extra, which the Docker image has); false: numpy, and numba is not loaded",
    )
    jit_cache_seed: Path | None = Field(
        None,
        description="a folder of compiled kernels (numba's cache, made in advance) copied into NUMBA_CACHE_DIR before they load, so that a fresh container does not compile them (the Docker image sets it)",
    )
    inplace_gate: bool = Field(
        True, description="transitions between two standing clips keep the legs on the interpolation (service.inplace)"
    )
    self_check: bool = Field(
        True,
        description="method dmin checks the generator against slerp on known gaps inside long enough clips (service.selfcheck); false: never, whatever the request asks",
    )
    batch_workers: int = Field(
        0,
        ge=0,
        le=16,
        description="micro-batching workers per process for POST /interpolate (0: two where each server process has two cores or more, else one)",
    )
    # Small enough that the two batcher workers alternate (one's Python work overlaps the other's
    # onnxruntime call), which serves more requests at concurrency 16 than larger batches do
    # (docs/benchmarks.md, "Service speed").
    max_micro_batch: int = Field(8, ge=1, le=256, description="most concurrent requests run as one batch")

    # Limits (each violation is a 4xx naming the limit).
    max_body_bytes: int = Field(16 * 1024 * 1024, ge=1024, description="request body size (413 above)")
    max_json_depth: int = Field(32, ge=4, le=512, description="nesting depth of a JSON body")
    max_frames: int = Field(20_000, ge=2, description="frames per clip")
    max_joints: int = Field(512, ge=1, description="joints per skeleton")
    max_gap: int | None = Field(None, ge=1, description="gap length; never more than the model's max_gap")
    max_batch_items: int = Field(64, ge=1, description="items in one /interpolate/batch request")
    # Work budgets, in joint-frames (one joint in one frame, read or written): what a request's
    # time and memory grow with, where the limits above bound each factor alone (512 joints x
    # 20,000 frames fit them). The defaults aim at about a second of one core for the heaviest
    # request they accept (docs/security.md, "Work budgets"; scripts/load_test.py --heavy).
    max_work: int = Field(
        4_000_000,
        ge=1,
        description="one transition's joints x (frames of both clips read + frames written); 422 too_much_work above",
    )
    max_batch_work: int = Field(
        6_000_000, ge=1, description="the same summed over one /interpolate/batch body (a repeated clip counted once)"
    )
    max_output: int = Field(
        500_000, ge=1, description="joints x generated frames in one response, summed over a batch (bounds its size)"
    )
    max_benchmark_runs: int = Field(200, ge=1, description="bound on GET /benchmark?runs=N")
    max_benchmark_work: int = Field(
        6000, ge=1, description="bound on GET /benchmark's runs x the sum of its gaps (generated frames)"
    )

    # glibc gives the threads that allocate their own malloc arenas (up to 8 per core), which
    # keep freed memory, so RSS grows with the number of concurrent request threads; two arenas
    # keep it flat at the same throughput (docs/benchmarks.md, "Load").
    malloc_arenas: int = Field(
        2, ge=0, le=64, description="glibc malloc arenas (M_ARENA_MAX) of the server process; 0: glibc's default"
    )
    # glibc slides its mmap and trim thresholds up as large blocks are freed, so after a heavy
    # request a body-sized block can stay free at the top of a thread's arena, which malloc_trim
    # never gives back (service.memory): fixed thresholds give it back when it is freed.
    malloc_trim_from: int = Field(
        8 << 20,
        ge=0,
        le=1 << 30,
        description="bytes of free memory at the top of a malloc arena from which glibc gives them back (M_TRIM_THRESHOLD, fixed, with the mmap threshold fixed at 32 MiB); 0: glibc's sliding thresholds",
    )
    # A worker thread holding the GIL keeps it for up to this long before the event loop gets
    # a turn: Python's 5 ms default, paid several times per request, is what /health waits
    # behind while large requests run (docs/security.md, the event-loop guarantee).
    gil_switch_ms: float = Field(
        1.0, gt=0, le=100, description="the interpreter's thread switch interval (sys.setswitchinterval), in ms"
    )
    # Python work (parsing, IK, JSON) holds the GIL, so one process tops out near one core's
    # worth of requests; each worker is a process with its own sessions and its own memory
    # (docs/benchmarks.md, "Service speed").
    workers: int = Field(
        1, ge=1, le=64, description="server processes (uvicorn workers), each with its own sessions and memory"
    )
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    api_token: SecretStr | None = Field(
        None, description="when set, every route but /health and /ready needs it"
    )
    cors_origins: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="comma-separated allowed origins; empty: CORS closed"
    )
    log_level: str = "info"

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _split_origins(cls, v: object) -> object:
        # A comma-separated env var is friendlier than the JSON list pydantic-settings expects.
        if isinstance(v, str):
            return [o.strip() for o in v.split(",") if o.strip()]
        return v

    @field_validator("api_token", mode="before")
    @classmethod
    def _empty_token_is_none(cls, v: object) -> object:
        # DMIN_API_TOKEN= (empty) must not turn auth on with an empty secret.
        return None if isinstance(v, str) and not v.strip() else v


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()
