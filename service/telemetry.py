"""The service's telemetry: Prometheus metrics of one instance (own registry, so several apps can live in
one process). Not to be confused with `metric/`, the learned distance the service serves."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

# Sub-millisecond buckets first: a single-image call, a hand-off or a batching wait lives there.
LATENCY_BUCKETS = (0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0)  # fmt: skip
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024)


class Metrics:
    """Counters and histograms for requests, batches and model versions."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "dpn_requests", "Requests answered", ["transport", "endpoint", "status"], registry=r
        )
        self.latency = Histogram(
            "dpn_request_latency_seconds",
            "Time from request arrival to reply",
            ["transport", "endpoint"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.batch_images = Histogram(
            "dpn_batch_images", "Images per forward pass", ["model"], buckets=BATCH_BUCKETS, registry=r
        )
        self.batch_requests = Histogram(
            "dpn_batch_requests",
            "Requests coalesced into one forward pass",
            ["model"],
            buckets=BATCH_BUCKETS,
            registry=r,
        )
        self.forward_latency = Histogram(
            "dpn_forward_seconds",
            "Duration of one forward pass",
            ["model"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.zenoh_queue = Histogram(
            "dpn_zenoh_queue_seconds",
            "Time from a Zenoh query's arrival to a worker starting on it",
            ["endpoint"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.batch_wait = Histogram(
            "dpn_batch_wait_seconds",
            "Time a request's images waited in the batcher before their forward pass started (0: inline)",
            ["model"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.active_version = Gauge("dpn_active_version", "Active version per model", ["model"], registry=r)
        self.loaded_versions = Gauge(
            "dpn_loaded_versions", "Versions loaded per model", ["model"], registry=r
        )
        self.swaps = Counter("dpn_version_swaps", "Switches of the active version", ["model"], registry=r)
        self.refused = Counter(
            "dpn_refused_versions",
            "Versions refused at load (bad weights, hash, architecture, warm-up)",
            ["model"],
            registry=r,
        )
        self.overloaded = Counter(
            "dpn_overloaded",
            "Requests refused with 503 because the queue or in-flight bound was reached",
            registry=r,
        )
        self.goals = Gauge("dpn_goals", "Registered goal images", registry=r)

    def render(self) -> bytes:
        return generate_latest(self.registry)
