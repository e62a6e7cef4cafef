"""Waiting for an in-process app's warm-up: ``wait_ready(client)`` before any request that needs
the models (/model, /interpolate...). tests/ is on sys.path (pytest's rootdir insertion).

The app starts its warm-up inference in a background thread at start-up and answers 503
``not_ready`` until it has passed (docs/service.md), so a test that calls a model route right
after ``TestClient.__enter__`` races it. This waits on the warm-up thread itself (a join with a
deadline, no sleep) and then requires ``GET /ready`` to say 200.
"""

from __future__ import annotations

from fastapi.testclient import TestClient

# One warm-up inference of each model; a busy CI machine is slow.
READY_TIMEOUT_S = 60.0


def wait_ready(client: TestClient, timeout: float = READY_TIMEOUT_S) -> None:
    """Block until ``client``'s app has finished its warm-up; fail if it is not ready then."""
    state = client.app.state.dmin  # type: ignore[attr-defined]  # a FastAPI app from create_app
    thread = state.warmup_thread
    if thread is not None:  # None when DMIN_WARMUP is off: ready from the start
        thread.join(timeout)
        assert not thread.is_alive(), f"the warm-up did not finish within {timeout} s"
    r = client.get("/ready")
    assert r.status_code == 200, r.text
