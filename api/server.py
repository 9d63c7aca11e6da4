"""Run an app with uvicorn in a background thread: ``HttpServer(app, host, port)``.

``start()`` returns once the socket listens (``.port`` is the bound port, also for port 0) and
raises if uvicorn could not start (port taken...); ``stop()`` returns in bounded time: streams
are closed by the app's shutdown and ``timeout_graceful_shutdown`` cuts any handler still
waiting.  A demo app (every endpoint open) is refused on a non-loopback host.  This module must
never install signal handlers (uvicorn does so only on the main thread) or block forever.
"""

from __future__ import annotations

import ipaddress
import threading
import time

import uvicorn


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class _Server(uvicorn.Server):
    def install_signal_handlers(self) -> None:  # the caller owns signals
        pass


class HttpServer:
    def __init__(self, app, host: str = "127.0.0.1", port: int = 8000, *,
                 graceful_timeout_s: float = 2.0, log_level: str = "warning"):
        auth = getattr(getattr(app, "state", None), "auth", None)
        if auth is not None and auth.demo and not is_loopback(host):
            raise ValueError(f"demo mode opens every endpoint, so it binds loopback only, not {host!r}; "
                             "use 127.0.0.1 or configure tokens and run without demo")
        self.app = app
        self.host = host
        self.port = port
        self.graceful_timeout_s = graceful_timeout_s
        self.config = uvicorn.Config(app, host=host, port=port, log_level=log_level, lifespan="on",
                                     ws="websockets-sansio", timeout_graceful_shutdown=graceful_timeout_s,
                                     ws_ping_interval=20.0, ws_ping_timeout=20.0, access_log=False,
                                     # compressing each ~2 KB frame once per client cost ~40 % of
                                     # the fan-out CPU (profiled); frames are small, so send them as is
                                     ws_per_message_deflate=False)
        self.server = _Server(self.config)
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def _run(self) -> None:
        try:
            self.server.run()
        except BaseException as exc:  # noqa: BLE001 — reported by start()
            self._error = exc

    def start(self, timeout_s: float = 10.0) -> "HttpServer":
        self._thread = threading.Thread(target=self._run, name="bodycap-http", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + timeout_s
        while not self.server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"HTTP server could not start on {self.host}:{self.port}"
                                   + (f": {self._error}" if self._error else
                                      " (port in use? see the log above)"))
            time.sleep(0.01)
        for server in self.server.servers:
            for sock in server.sockets:
                self.port = sock.getsockname()[1]
                break
        return self

    def stop(self, timeout_s: float | None = None) -> None:
        if self._thread is None:
            return
        self.server.should_exit = True
        self._thread.join(timeout_s if timeout_s is not None else self.graceful_timeout_s + 3.0)
        if self._thread.is_alive():
            self.server.force_exit = True
            self._thread.join(2.0)
        self._thread = None

    def __enter__(self) -> "HttpServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
