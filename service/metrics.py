"""Prometheus metrics, in a registry per app so that tests can build many apps in one process."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

# Milliseconds-scale buckets: the pipeline's stages run from well under a millisecond to tens.
_LATENCY_BUCKETS = (
    0.0005,
    0.001,
    0.002,
    0.003,
    0.005,
    0.0075,
    0.01,
    0.015,
    0.02,
    0.03,
    0.05,
    0.075,
    0.1,
    0.2,
    0.5,
    1.0,
    2.5,
    5.0,
)


@dataclass
class Metrics:
    registry: CollectorRegistry = field(default_factory=lambda: CollectorRegistry(auto_describe=True))

    def __post_init__(self) -> None:
        r = self.registry
        self.requests = Counter(
            "dmin_http_requests",
            "HTTP requests by route, method and status",
            ["route", "method", "status"],
            registry=r,
        )
        self.latency = Histogram(
            "dmin_http_request_duration_seconds",
            "HTTP request latency by route",
            ["route", "method"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.in_flight = Gauge("dmin_http_requests_in_flight", "requests being served", registry=r)
        self.generator = Histogram(
            "dmin_generator_forward_seconds",
            "generator forward pass time",
            ["batch"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.ain = Histogram(
            "dmin_ain_forward_seconds", "AIN forward pass time", buckets=_LATENCY_BUCKETS, registry=r
        )
        self._stages: dict[str, Any] = {}
        self.stage = Histogram(
            "dmin_pipeline_stage_seconds",
            "pipeline time per stage",
            ["stage"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.transitions = Counter(
            "dmin_transitions", "transitions generated", ["method", "frames_source"], registry=r
        )
        self.self_checks = Counter(
            "dmin_self_checks", "self-checked transitions by the method they answered with", ["method"], registry=r
        )
        self.errors = Counter("dmin_errors", "error responses by code", ["code"], registry=r)
        self.micro_batch = Histogram(
            "dmin_micro_batch_size",
            "POST /interpolate requests run together",
            buckets=(1, 2, 4, 8, 16, 32, 64),
            registry=r,
        )

    def observe_stage(self, stage: str, seconds: float) -> None:
        # The labelled child once per stage: a batch observes ~8 stages per transition.
        child = self._stages.get(stage)
        if child is None:
            child = self._stages[stage] = self.stage.labels(stage)
        child.observe(seconds)

    def batch_label(self, b: int) -> str:
        # Bounded label values: exact for small batches, bucketed above.
        for edge in (1, 2, 4, 8, 16, 32, 64):
            if b <= edge:
                return str(edge)
        return "64+"
