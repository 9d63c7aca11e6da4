"""A userspace TCP proxy that can delay and stall a link (``tc netem`` stands in where it is absent).

    python proxy.py LISTEN_HOST:PORT UPSTREAM_HOST:PORT

Every connection accepted on LISTEN is paired with a new connection to UPSTREAM, and bytes are
copied both ways.  Commands, one a line on stdin:

- ``stall S``: stop moving bytes (both directions) for S seconds.  The proxy stops reading, so the
  kernel buffers fill and the senders see a link that stalls, as on a wifi dropout;
- ``delay S``: from then on, each chunk is forwarded S seconds after it was read (0: none);
- ``quit``: close everything and exit 0 (also on end of stdin or SIGTERM).

It prints one line per event on stdout (``ready``, ``stalled S``, ``resumed``, ``accepted``,
``closed N bytes``), flushed, so a test can wait on them.  When one side of a pair closes, the
other is closed too.  At most :data:`MAX_PAIRS` connections at once; reads are bounded
(:data:`CHUNK` bytes) and so is the delay queue (:data:`MAX_QUEUED` chunks per direction).
"""

from __future__ import annotations

import queue
import signal
import socket
import sys
import threading
import time

CHUNK = 65536
MAX_PAIRS = 64
MAX_QUEUED = 4096


def say(text: str) -> None:
    print(text, flush=True)


def address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host, int(port)


class Link:
    """Shared state of every pair: the stall deadline and the delay."""

    def __init__(self):
        self.lock = threading.Lock()
        self.stalled_until = 0.0
        self.delay_s = 0.0
        self.closing = threading.Event()

    def wait_while_stalled(self) -> None:
        while not self.closing.is_set():
            with self.lock:
                remaining = self.stalled_until - time.monotonic()
            if remaining <= 0:
                return
            self.closing.wait(min(remaining, 0.05))


def pump(src: socket.socket, dst: socket.socket, link: Link, counter: list[int]) -> None:
    """Copy src → dst (read side and write side in two threads, joined by a bounded queue)."""
    chunks: queue.Queue = queue.Queue(MAX_QUEUED)

    def writer() -> None:
        try:
            while True:
                item = chunks.get()
                if item is None:
                    break
                due, data = item
                while not link.closing.is_set() and (wait := due - time.monotonic()) > 0:
                    link.closing.wait(min(wait, 0.05))
                link.wait_while_stalled()
                dst.sendall(data)
                counter[0] += len(data)
        except OSError:
            pass
        finally:
            for s in (dst, src):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    out = threading.Thread(target=writer, daemon=True)
    out.start()
    try:
        while not link.closing.is_set():
            link.wait_while_stalled()  # not reading while stalled: the sender's buffers fill up
            data = src.recv(CHUNK)
            if not data:
                break
            with link.lock:
                due = time.monotonic() + link.delay_s
            chunks.put((due, data))
    except OSError:
        pass
    finally:
        chunks.put(None)
        out.join()


def serve(listener: socket.socket, upstream: tuple[str, int], link: Link) -> None:
    pairs = threading.BoundedSemaphore(MAX_PAIRS)
    while not link.closing.is_set():
        try:
            client, _ = listener.accept()
        except OSError:
            return
        if not pairs.acquire(blocking=False):
            client.close()
            continue
        try:
            server = socket.create_connection(upstream, timeout=5.0)
            server.settimeout(None)
        except OSError as err:
            say(f"upstream refused: {err}")
            client.close()
            pairs.release()
            continue
        for s in (client, server):
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        say("accepted")

        def run(client=client, server=server) -> None:
            counts = [0], [0]
            threads = [threading.Thread(target=pump, args=(client, server, link, counts[0]), daemon=True),
                       threading.Thread(target=pump, args=(server, client, link, counts[1]), daemon=True)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            client.close()
            server.close()
            pairs.release()
            say(f"closed {counts[0][0]} {counts[1][0]} bytes")

        threading.Thread(target=run, daemon=True).start()


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    listen, upstream = address(argv[0]), address(argv[1])
    link = Link()
    listener = socket.socket()
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    listener.bind(listen)
    listener.listen(16)
    signal.signal(signal.SIGTERM, lambda *_: link.closing.set())
    threading.Thread(target=serve, args=(listener, upstream, link), daemon=True).start()
    say("ready")

    def commands() -> None:
        for line in sys.stdin:
            words = line.split()
            if not words:
                continue
            if words[0] == "quit":
                break
            try:
                value = float(words[1])
            except (IndexError, ValueError):
                say(f"bad command {line.strip()!r}")
                continue
            if words[0] == "stall":
                with link.lock:
                    link.stalled_until = time.monotonic() + value
                say(f"stalled {value}")
                link.closing.wait(value)
                say("resumed")
            elif words[0] == "delay":
                with link.lock:
                    link.delay_s = max(0.0, value)
                say(f"delay {value}")
            else:
                say(f"bad command {line.strip()!r}")
        link.closing.set()

    threading.Thread(target=commands, daemon=True).start()
    while not link.closing.wait(0.5):
        pass
    listener.close()
    say("quit")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
