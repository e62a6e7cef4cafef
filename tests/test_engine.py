"""The Engine's lifecycle: the thread pools it owns are shut down by ``close()`` (or ``with``),
and the app's lifespan closes the engine it loaded."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
from dmin.service.app import create_app
from dmin.service.engine import SPLIT_BATCH, Engine
from dmin.service.settings import Settings
from fastapi.testclient import TestClient


def _pool_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith(("dmin-batch", "dmin-forward"))]


def _busy(e: Engine) -> None:
    """A split forward pass and a background one, so that both pools have started threads."""
    lay = e.layout
    canvas = np.zeros((SPLIT_BATCH, lay.canvas, lay.width), dtype=np.float32)
    mask = np.zeros((SPLIT_BATCH, lay.canvas, 3), dtype=np.float32)
    e.generate(canvas, mask, split=True)
    e.submit(canvas[:1], mask[:1]).result()


def test_close_shuts_the_pools_down(onnx_pair: tuple[Path, Path]) -> None:
    before = set(_pool_threads())
    with Engine(*onnx_pair, batch_threads=2) as e:
        pools = [e._pool, e._background]
        assert all(p is not None for p in pools) and e.can_overlap
        _busy(e)
        mine = [t for t in _pool_threads() if t not in before]
        assert mine
    assert all(p._shutdown for p in pools if p is not None)  # type: ignore[attr-defined]
    assert not any(t.is_alive() for t in mine)
    assert not e.can_overlap
    e.close()  # idempotent
    # A closed engine still runs whole forward passes (a warm-up that outlives shutdown).
    e.warm_up()


def test_an_engine_without_split_owns_no_pool(onnx_pair: tuple[Path, Path]) -> None:
    e = Engine(*onnx_pair)
    assert e._pool is None and e._background is None
    e.close()


def test_the_lifespan_closes_the_engine(onnx_pair: tuple[Path, Path]) -> None:
    settings = Settings(generator_path=onnx_pair[0], ain_path=onnx_pair[1], batch_threads=2, warmup=False)
    app = create_app(settings)
    before = set(_pool_threads())
    with TestClient(app) as client:
        engine = client.app.state.dmin.engine  # type: ignore[attr-defined]
        pools = [engine._pool, engine._background]
        assert all(p is not None for p in pools)
        _busy(engine)
        mine = [t for t in _pool_threads() if t not in before]
    assert all(p._shutdown for p in pools)
    assert mine and not any(t.is_alive() for t in mine)
    assert app.state.dmin.engine is None
