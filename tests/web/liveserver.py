"""The real service (``dmin serve`` under uvicorn) on a free loopback port, for the client tests
(Blender add-on, web page): ``with live_server(generator, ain, log) as base_url: ...``."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

from localserver import local_server


@contextlib.contextmanager
def live_server(generator: Path, ain: Path, log_path: Path, token: str = "", timeout_s: float = 90.0) -> Iterator[str]:
    env = {**os.environ, "DMIN_GENERATOR_PATH": str(generator), "DMIN_AIN_PATH": str(ain), "DMIN_API_TOKEN": token}
    with local_server(env, log_path, timeout_s) as srv:
        yield srv.base
