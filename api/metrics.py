"""Prometheus text exposition (format 0.0.4), written by hand, plus the HTTP request counter.

:func:`render` turns the runtime's ``metrics()`` dict and the API's own counters into text.
Runtime names become ``bodycap_<name>``; a name ending in ``_total`` is a counter, anything else
a gauge; a ``{label: value}`` dict becomes one labelled series per entry (label name from the
metric name: ``..._by_<label>`` or a ``key=value[,key=value]`` label string, else ``key``).
This module must never raise on odd input: a value that is not a finite number is skipped and
counted in ``bodycap_metrics_skipped``.
"""

from __future__ import annotations

import math
import re

from api.streaming import LATENCY_BUCKETS, FrameHub

_BAD_NAME = re.compile(r"[^a-zA-Z0-9_:]")
_BAD_LABEL = re.compile(r"[^a-zA-Z0-9_]")


def metric_name(name: str) -> str:
    name = _BAD_NAME.sub("_", str(name))
    if not name.startswith("bodycap_"):
        name = "bodycap_" + name
    return name


def _escape(value: str) -> str:
    return str(value).replace("\\", "\\\\").replace("\"", "\\\"").replace("\n", "\\n")


def _number(value) -> str | None:
    if isinstance(value, bool):
        return "1" if value else "0"
    if not isinstance(value, (int, float)):
        return None
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return repr(value) if isinstance(value, float) else str(value)


def _labels(pairs: list[tuple[str, str]]) -> str:
    if not pairs:
        return ""
    return "{" + ",".join(f'{_BAD_LABEL.sub("_", k)}="{_escape(v)}"' for k, v in pairs) + "}"


def _label_pairs(metric: str, label: str) -> list[tuple[str, str]]:
    label = str(label)
    if "=" in label:
        pairs = []
        for part in label.split(","):
            key, _, value = part.partition("=")
            pairs.append((key.strip() or "key", value.strip()))
        return pairs
    match = re.search(r"_by_([a-z_]+?)(?:_total)?$", metric)
    return [(match.group(1) if match else "key", label)]


class Exposition:
    """Accumulates metric families and renders them."""

    def __init__(self):
        self.lines: list[str] = []
        self.skipped = 0

    def family(self, name: str, kind: str, help_text: str, samples) -> None:
        """``samples``: iterable of ``(labels: list[(k, v)], value)``."""
        rendered = []
        for labels, value in samples:
            text = _number(value)
            if text is None:
                self.skipped += 1
                continue
            rendered.append(f"{name}{_labels(labels)} {text}")
        if not rendered:
            return
        self.lines.append(f"# HELP {name} {help_text}")
        self.lines.append(f"# TYPE {name} {kind}")
        self.lines.extend(rendered)

    def histogram(self, name: str, help_text: str, bounds, counts, total: float, n: int) -> None:
        self.lines.append(f"# HELP {name} {help_text}")
        self.lines.append(f"# TYPE {name} histogram")
        cumulative = 0
        for bound, count in zip(bounds, counts):
            cumulative += count
            self.lines.append(f'{name}_bucket{{le="{bound}"}} {cumulative}')
        self.lines.append(f'{name}_bucket{{le="+Inf"}} {n}')
        self.lines.append(f"{name}_sum {total!r}")
        self.lines.append(f"{name}_count {n}")

    def text(self) -> str:
        return "\n".join(self.lines) + "\n"


def _runtime_histogram(out: Exposition, base: str, buckets: dict, total, count) -> bool:
    """Render ``<base>_bucket`` (``{"le=<bound>": cumulative}``), ``_sum``, ``_count`` as one family."""
    series = []
    for label, value in buckets.items():
        key, _, bound = str(label).partition("=")
        if key.strip() != "le" or _number(value) is None or _number(total) is None or _number(count) is None:
            return False
        try:
            order = float(bound)
        except ValueError:
            return False
        series.append((order, bound.strip(), value))
    name = metric_name(base)
    out.lines.append(f"# HELP {name} runtime histogram {base}")
    out.lines.append(f"# TYPE {name} histogram")
    for _, bound, value in sorted(series):
        out.lines.append(f'{name}_bucket{{le="{_escape(bound)}"}} {_number(value)}')
    out.lines.append(f"{name}_sum {_number(total)}")
    out.lines.append(f"{name}_count {_number(count)}")
    return True


def add_runtime(out: Exposition, metrics: dict) -> None:
    metrics = dict(metrics)
    for key in [k for k in metrics if str(k).endswith("_bucket") and isinstance(metrics[k], dict)]:
        base = str(key)[: -len("_bucket")]
        if base + "_sum" in metrics and base + "_count" in metrics:
            if _runtime_histogram(out, base, metrics[key], metrics[base + "_sum"], metrics[base + "_count"]):
                for suffix in ("_bucket", "_sum", "_count"):
                    metrics.pop(base + suffix, None)
    for raw_name, value in sorted(metrics.items(), key=lambda kv: str(kv[0])):
        name = metric_name(raw_name)
        kind = "counter" if name.endswith("_total") else "gauge"
        if isinstance(value, dict):
            samples = [(_label_pairs(name, label), v) for label, v in sorted(value.items(), key=lambda kv: str(kv[0]))]
        else:
            samples = [([], value)]
        out.family(name, kind, f"runtime metric {raw_name}", samples)


def add_streams(out: Exposition, hub: FrameHub) -> None:
    stats = hub.stats
    out.family("bodycap_stream_clients", "gauge", "connected stream clients",
               [([("transport", k)], v) for k, v in hub.client_counts().items()])
    out.family("bodycap_stream_connections_total", "counter", "stream connections accepted",
               [([("transport", k)], v) for k, v in stats.connections_total.items()])
    out.family("bodycap_stream_frames_sent_total", "counter", "frames handed to stream clients",
               [([("transport", k)], v) for k, v in stats.frames_sent.items()])
    out.family("bodycap_stream_frames_dropped_total", "counter",
               "frames skipped for a slow client (credit window full, write buffer not empty, queue full)",
               [([("reason", k)], v) for k, v in stats.frames_dropped.items()])
    out.family("bodycap_stream_disconnects_total", "counter", "stream clients gone, by reason",
               [([("reason", k)], v) for k, v in stats.disconnects.items()])
    out.family("bodycap_stream_bad_client_messages_total", "counter",
               "client messages that were not a valid ack/window message (ignored)",
               [([], stats.bad_client_messages)])
    out.family("bodycap_api_frames_in_total", "counter", "frames received by the API from the runtime",
               [([], hub.frames_in)])
    out.histogram("bodycap_stream_frame_age_seconds",
                  "age of a frame (since its server time) when handed to a client's transport",
                  LATENCY_BUCKETS, stats.latency_counts, stats.latency_sum, stats.latency_n)


def route_template(scope, status: int) -> str:
    """The route of a request with its path parameters put back as ``{name}`` (bounded labels)."""
    if status == 404 or "endpoint" not in scope:
        return "unmatched"
    parts = scope.get("path", "").split("/")
    for name, value in (scope.get("path_params") or {}).items():
        for i in range(len(parts) - 1, -1, -1):
            if parts[i] == str(value):
                parts[i] = "{" + name + "}"
                break
    return "/".join(parts)


def add_http(out: Exposition, counts: dict) -> None:
    out.family("bodycap_http_requests_total", "counter", "HTTP requests by route and status",
               [([("method", m), ("route", r), ("status", str(s))], n)
                for (m, r, s), n in sorted(counts.items())])


def render(metrics: dict, hub: FrameHub, http_counts: dict) -> str:
    out = Exposition()
    add_runtime(out, metrics if isinstance(metrics, dict) else {})
    add_streams(out, hub)
    add_http(out, dict(http_counts))
    out.family("bodycap_metrics_skipped", "gauge", "metric values skipped (not finite numbers)",
               [([], out.skipped)])
    return out.text()


class RequestCounter:
    """Pure ASGI middleware counting HTTP requests by (method, route template, status).

    WebSocket and lifespan traffic passes straight through untouched.
    """

    def __init__(self, app, counts: dict):
        self.app = app
        self.counts = counts

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status_box = [500]

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                status_box[0] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            key = (scope.get("method", "?"), route_template(scope, status_box[0]), status_box[0])
            self.counts[key] = self.counts.get(key, 0) + 1
