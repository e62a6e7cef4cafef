"""The Ray backend of ``dmin batch --ray ADDRESS`` (the ``cluster`` extra; ray is imported here,
lazily, and nowhere else).

One actor per worker, each holding one model session (a :class:`~dmin.service.bulk.Worker`);
chunks of rows go to the actors with at most two in flight per actor, and each chunk's outcomes
are yielded as soon as it finishes (streamed back to the driver, which writes the files). The
clips travel inside the tasks (Ray's object store), so the workers need no shared file system;
the model files must exist on every node (the bundled model does wherever dmin is installed).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from typing import TYPE_CHECKING, Any

from dmin.service.bulk import Outcome, Task, Worker
from dmin.service.bulk_job import Backend, failed

if TYPE_CHECKING:
    from dmin.service.settings import Settings

log = logging.getLogger(__name__)

IN_FLIGHT = 2  # chunks per actor: one running, one queued so the actor never waits on the driver


class _Session:
    """The actor's body: one Worker (Engine + Pipeline) for the actor's lifetime."""

    def __init__(self, settings: Settings) -> None:
        self.worker = Worker(settings)

    def run(self, tasks: list[Task]) -> list[Outcome]:
        return self.worker.run(tasks)


def _connect(address: str, workers: int | None) -> tuple[Any, bool]:
    """(the ray module, whether this call started Ray). ``local`` starts a private instance
    with ``workers`` CPUs; anything else is ray.init's address (``auto``, ``host:port``,
    ``ray://host:port``). A process that has already called ray.init keeps its instance."""
    try:
        import ray
    except ImportError:
        raise SystemExit(
            "dmin batch --ray needs the cluster extra: pip install 'dmin-serve[cluster]'"
        ) from None
    if ray.is_initialized():
        return ray, False
    if address == "local":
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    else:
        ray.init(address=address, log_to_driver=False)
    return ray, True


def ray_backend(address: str, settings: Settings, workers: int | None = None) -> Backend:
    """A backend of ``workers`` actors (default: one per CPU of the cluster), 1 CPU each."""

    def run(chunks: Iterable[list[Task]]) -> Iterator[list[Outcome]]:
        ray, started = _connect(address, workers)
        actors: list[Any] = []
        try:
            n = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
            actor_cls = ray.remote(num_cpus=1)(_Session)
            actors = [actor_cls.remote(settings) for _ in range(n)]
            log.info("ray: %d workers", n)
            yield from _dispatch(ray, actors, chunks)
        finally:
            for a in actors:  # their sessions go with them, on a shared cluster too
                ray.kill(a)
            if started:
                ray.shutdown()

    return run


def _dispatch(ray: Any, actors: list[Any], chunks: Iterable[list[Task]]) -> Iterator[list[Outcome]]:
    it = iter(chunks)
    running: dict[Any, tuple[Any, list[Task]]] = {}  # result ref -> (actor, chunk)

    def submit(actor: Any) -> None:
        c = next(it, None)
        if c is not None:
            running[actor.run.remote(c)] = (actor, c)

    for _ in range(IN_FLIGHT):
        for a in actors:
            submit(a)
    alive = len(actors)
    while running:
        ready, _ = ray.wait(list(running), num_returns=1)
        actor, c = running.pop(ready[0])
        try:
            yield ray.get(ready[0])
        except ray.exceptions.RayActorError as exc:  # the actor is gone: its rows are reported
            yield failed(c, exc)
            alive -= 1
            continue
        except Exception as exc:  # one task failed as a whole: its rows are reported, the rest go on
            yield failed(c, exc)
        submit(actor)
    if alive < len(actors):
        log.error("ray: %d of %d workers died", len(actors) - alive, len(actors))
    for c in it:  # left over when every actor died
        yield failed(c, RuntimeError("no ray worker left"))
