"""The client of the multi-host test: what an analyst's machine sees, as JSON lines.

    python observer.py SUIT ROUTER_ENDPOINT OUT_FILE [NAME=HTTP_URL ...]

A zenoh client session connected to the router subscribes to the suit's pose frames and raw
samples; a thread polls ``/api/v1/health`` and ``/api/v1/suits`` of each named server every
0.25 s.  Each event is one JSON line of OUT_FILE (flushed every 0.1 s), with the arrival time
``t`` (wall clock, s):

- ``{"k": "f", "t", "seq", "time"}``: a pose frame (its sequence number and frame time);
- ``{"k": "r", "t", "seg", "seq", "n", "tus"}``: a raw batch (first sample's sequence number,
  sample count, first sample's node time in µs);
- ``{"k": "h", "t", "srv", "health", "suits"}``: one poll of a server (``null`` where it did not
  answer);
- ``{"k": "bad", "t", "what"}``: a payload that did not parse (counted, never fatal).

Runs until SIGTERM/SIGINT, then exits 0.  Only the test reads the file; nothing here is bounded
beyond the run's length.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
import urllib.request
from pathlib import Path

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from server.protocol import keys, wire  # noqa: E402
from server.protocol.zenoh_config import build_config  # noqa: E402


class Out:
    def __init__(self, path: str):
        self._file = open(path, "a", encoding="utf-8")
        self._lock = threading.Lock()
        self._lines: list[str] = []

    def write(self, doc: dict) -> None:
        line = json.dumps(doc, separators=(",", ":"))
        with self._lock:
            self._lines.append(line)

    def flush(self) -> None:
        with self._lock:
            lines, self._lines = self._lines, []
        if lines:
            self._file.write("\n".join(lines) + "\n")
            self._file.flush()


def _get(url: str):
    try:
        with urllib.request.urlopen(url, timeout=1.0) as reply:
            return json.loads(reply.read())
    except (OSError, ValueError):
        return None


def main(argv: list[str]) -> int:
    suit, endpoint, out_path, *servers = argv
    out = Out(out_path)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())

    def on_frame(sample) -> None:
        t = time.time()
        try:
            doc = json.loads(sample.payload.to_bytes())
            out.write({"k": "f", "t": t, "seq": doc["seq"], "time": doc["time"]})
        except (ValueError, KeyError, TypeError):
            out.write({"k": "bad", "t": t, "what": "frame"})

    def on_raw(sample) -> None:
        t = time.time()
        try:
            batch = wire.decode_batch(sample.payload.to_bytes())
            _, _, segment = keys.parse(str(sample.key_expr))
            out.write({"k": "r", "t": t, "seg": segment, "seq": batch.seq, "n": batch.count,
                       "tus": int(batch.t_us[0]) if len(batch) else None})
        except ValueError:
            out.write({"k": "bad", "t": t, "what": "raw"})

    def poll() -> None:
        named = [s.split("=", 1) for s in servers]
        while not stop.wait(0.25):
            for name, url in named:
                out.write({"k": "h", "t": time.time(), "srv": name, "health": _get(f"{url}/api/v1/health"),
                           "suits": _get(f"{url}/api/v1/suits")})

    config = build_config("client", connect=[endpoint])
    config.insert_json5("mode", '"client"')
    session = zenoh.open(config)
    subscribers = [session.declare_subscriber(keys.pose(suit), on_frame),
                   session.declare_subscriber(keys.imu_pattern(suit), on_raw)]
    threading.Thread(target=poll, daemon=True).start()
    print("observer: ready", flush=True)
    while not stop.wait(0.1):
        out.flush()
    for sub in subscribers:
        sub.undeclare()
    session.close()
    out.flush()
    print("observer: stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
