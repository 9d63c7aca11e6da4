"""The sessions the API serves: a session store plus the analyses and exports of its files.

:class:`RecordedSessions` implements ``server.interface.SessionService`` over any
``SessionStore`` (the live recorder): listing, labels, start/stop and delete go to the store;
``session_analysis``, ``session_comparison`` and ``session_export`` run the offline tools on the
files the store names.

Heavy reads run outside the server process, so they never take the live path's CPU, memory or
GIL: each analysis, comparison or export is a child process (``python -m server.offline.service``) started
by a :class:`JobPool` — at most ``max_workers`` at once (others wait in a list of at most
``max_waiting``, beyond which :class:`server.interface.JobsBusy` is raised), each with its
address space capped (``resource.setrlimit(RLIMIT_AS)``, ``memory_limit_bytes``), a lower CPU
priority (``nice``) and a run-time limit; :meth:`HeavyJob.cancel` kills the child at once (the
API does when its client goes).  Results are cached in the parent: analyses per file version,
comparisons per set of file versions (and labels; the newest :data:`COMPARISONS_KEPT`), exports
beside the sessions (``<sessions>/.exports/``) until the session file changes.
"""

from __future__ import annotations

import collections
import json
import os
import pickle
import resource
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import uuid
import weakref
from pathlib import Path
from typing import Any, Callable

from server.interface import HeavyJob, JobsBusy, SessionInfo, SessionLabels, SessionStore
from server.session.store import FileVersionCache

_ROOT = Path(__file__).resolve().parents[2]  # the directory holding the ``server`` package
COMPARISONS_KEPT = 32


# ------------------------------------------------------------------------------------------
# Jobs in child processes
# ------------------------------------------------------------------------------------------

class DoneJob:
    """A :class:`server.interface.HeavyJob` whose value was known at once (a cache hit)."""

    def __init__(self, value: Any):
        self._value = value

    def poll(self) -> bool:
        return True

    def result(self) -> Any:
        return self._value

    def cancel(self) -> None:
        pass

    def wait(self, timeout_s: float | None = None) -> bool:
        return True


class ProcessJob:
    """One heavy read in a child process (see the module doc); made by :meth:`JobPool.submit`."""

    def __init__(self, pool: "JobPool", task: str, args: tuple, on_done: Callable[[Any], Any] | None):
        self.pool = pool
        self.task = task
        self.args = args
        self.on_done = on_done
        self.state = "waiting"  # waiting → running → ended | cancelled
        self.proc: subprocess.Popen | None = None
        self.started = 0.0
        self._dir: Path | None = None
        self._outcome: tuple | None = None
        self._lock = threading.Lock()

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def poll(self) -> bool:
        self.pool._dispatch()
        with self._lock:
            if self.state == "running":
                if self.proc.poll() is not None:
                    self._finish()
                elif time.monotonic() - self.started > self.pool.max_runtime_s:
                    self._kill(("error", f"the {self.task} ran longer than {self.pool.max_runtime_s:g} s "
                                         "and was stopped"))
            return self.state in ("ended", "cancelled")

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the job ended (or ``timeout_s``); True when it has."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self.poll():
            if deadline is not None and time.monotonic() >= deadline:
                return False
            proc = self.proc
            if proc is not None:
                try:
                    proc.wait(0.1)
                except subprocess.TimeoutExpired:
                    pass
            else:
                time.sleep(0.05)  # waiting for a free worker
        return True

    def result(self) -> Any:
        if not self.wait():
            raise RuntimeError("the job did not end")
        kind, *rest = self._outcome
        if kind == "ok":
            value = rest[0]
            return self.on_done(value) if self.on_done is not None else value
        if kind == "value":
            raise ValueError(rest[0])
        if kind == "memory":
            raise MemoryError(f"the {self.task} needed more memory than its cap of "
                              f"{self.pool.memory_limit_bytes // 2**20} MiB")
        raise RuntimeError(rest[0])

    def cancel(self) -> None:
        with self._lock:
            if self.state == "waiting":
                self.state = "cancelled"
                self._outcome = ("error", f"the {self.task} was cancelled")
                self.pool._forget(self)
            elif self.state == "running":
                self._kill(("error", f"the {self.task} was cancelled"))
        self.pool._dispatch()

    # --- under self._lock ---------------------------------------------------------------
    def _start(self) -> None:
        self._dir = Path(tempfile.mkdtemp(prefix="bodycap-job-"))
        request = {"task": self.task, "args": list(self.args), "memory_limit_bytes": self.pool.memory_limit_bytes,
                   "nice": self.pool.nice, "result": str(self._dir / "result.pickle")}
        env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
               "MPLBACKEND": "Agg", "PYTHONPATH": os.pathsep.join(
                   [str(_ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
        with open(self._dir / "stderr.txt", "wb") as err:
            self.proc = subprocess.Popen([sys.executable, "-m", "server.offline.service", json.dumps(request)],
                                         stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
                                         env=env, cwd=str(_ROOT), close_fds=True)
        limit = self.pool.memory_limit_bytes
        if limit > 0 and hasattr(resource, "prlimit"):  # at once; the child sets it again itself
            try:
                resource.prlimit(self.proc.pid, resource.RLIMIT_AS, (limit, limit))
            except OSError:
                pass  # it ended already, or not permitted: the child's own setrlimit holds
        self.started = time.monotonic()
        self.state = "running"

    def _kill(self, outcome: tuple) -> None:
        try:
            self.proc.kill()
        except OSError:
            pass
        self.proc.wait()
        self.state = "cancelled"
        self._outcome = outcome
        self._cleanup()
        self.pool._forget(self)

    def _finish(self) -> None:
        result = self._dir / "result.pickle"
        try:
            with open(result, "rb") as f:
                self._outcome = pickle.load(f)
        except (OSError, EOFError, pickle.UnpicklingError):
            try:
                tail = (self._dir / "stderr.txt").read_text(errors="replace").strip().splitlines()[-3:]
            except OSError:
                tail = []
            code = self.proc.returncode
            how = f"was killed by signal {-code}" if code < 0 else f"exited with status {code}"
            self._outcome = ("error", f"the {self.task} process {how}" + (f": {' / '.join(tail)}" if tail else ""))
        self.state = "ended"
        self._cleanup()
        self.pool._forget(self)

    def _cleanup(self) -> None:
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None


def _kill_all(jobs: set) -> None:
    for job in list(jobs):
        proc = job.proc
        if proc is not None and proc.poll() is None:
            proc.kill()


class JobPool:
    """At most ``max_workers`` heavy reads at once, each in its own child process."""

    def __init__(self, max_workers: int = 1, *, max_waiting: int = 8,
                 memory_limit_bytes: int = 2 * 2**30, max_runtime_s: float = 600.0, nice: int = 10):
        self.max_workers = max(1, int(max_workers))
        self.max_waiting = int(max_waiting)
        self.memory_limit_bytes = int(memory_limit_bytes)
        self.max_runtime_s = float(max_runtime_s)
        self.nice = int(nice)
        self._lock = threading.Lock()
        self._waiting: collections.deque[ProcessJob] = collections.deque()
        self._running: set[ProcessJob] = set()
        self.started_total = 0
        weakref.finalize(self, _kill_all, self._running)

    def submit(self, task: str, args: tuple, on_done: Callable[[Any], Any] | None = None) -> ProcessJob:
        job = ProcessJob(self, task, args, on_done)
        with self._lock:
            if len(self._waiting) >= self.max_waiting and len(self._running) >= self.max_workers:
                raise JobsBusy(f"{len(self._running)} heavy reads are running and {len(self._waiting)} "
                               f"are waiting (the most this server allows): retry later", retry_after_s=5.0)
            self._waiting.append(job)
        self._dispatch()
        return job

    def running(self) -> list[ProcessJob]:
        with self._lock:
            return list(self._running)

    def waiting(self) -> int:
        with self._lock:
            return len(self._waiting)

    def close(self) -> None:
        """Cancel every job (children killed)."""
        with self._lock:
            jobs = list(self._running) + list(self._waiting)
        for job in jobs:
            job.cancel()

    def _dispatch(self) -> None:
        """Start waiting jobs, oldest first, while a worker is free."""
        while True:
            with self._lock:
                if not self._waiting or len(self._running) >= self.max_workers:
                    return
                job = self._waiting.popleft()
                self._running.add(job)
            with job._lock:
                if job.state != "waiting":
                    with self._lock:
                        self._running.discard(job)
                    continue
                try:
                    job._start()
                except OSError as exc:
                    job.state, job._outcome = "ended", ("error", f"cannot start the {job.task} process: {exc}")
                    job._cleanup()
                    with self._lock:
                        self._running.discard(job)
                    continue
            with self._lock:
                self.started_total += 1

    def _forget(self, job: ProcessJob) -> None:
        with self._lock:
            self._running.discard(job)
            try:
                self._waiting.remove(job)
            except ValueError:
                pass


# ------------------------------------------------------------------------------------------
# The service
# ------------------------------------------------------------------------------------------

class RecordedSessions:
    """``SessionService`` = a ``SessionStore`` + analyses and exports of its sessions."""

    def __init__(self, store: SessionStore, sessions_dir: str | os.PathLike, *, jobs: JobPool | None = None):
        self.store = store
        self.sessions_dir = Path(sessions_dir)
        self.jobs = jobs if jobs is not None else JobPool()
        self._analyses = FileVersionCache()
        self._comparisons: collections.OrderedDict[tuple, dict] = collections.OrderedDict()
        self._comparisons_lock = threading.Lock()

    # --- the store's own operations ---------------------------------------------------------
    def list_sessions(self) -> list[SessionInfo]:
        return self.store.list_sessions()

    def get_session(self, session_id: str) -> SessionInfo:
        return self.store.get_session(session_id)

    def label_session(self, session_id: str, labels: SessionLabels) -> SessionInfo:
        return self.store.label_session(session_id, labels)

    def start_session(self, suit: str, labels: SessionLabels | None = None) -> SessionInfo:
        return self.store.start_session(suit, labels)

    def stop_session(self, session_id: str) -> SessionInfo:
        return self.store.stop_session(session_id)

    def delete_session(self, session_id: str) -> None:
        self.store.delete_session(session_id)

    def session_path(self, session_id: str) -> Path:
        return self.store.session_path(session_id)

    def recording_status(self) -> dict:
        return self.store.recording_status()

    # --- offline tools on a session's file, in child processes ------------------------------
    def analysis_job(self, session_id: str) -> HeavyJob:
        path = self.session_path(session_id)
        version = self._analyses.version(path)
        found, value = self._analyses.peek(path, version)
        if found:
            return DoneJob(value)

        def keep(summary: dict) -> dict:
            self._analyses.put(path, version, summary)
            return summary

        return self.jobs.submit("analysis", (str(path),), keep)

    def comparison_job(self, session_ids: list[str], labels: list[str] | None = None) -> HeavyJob:
        """The comparison of the sessions (``server.offline.compare``, the first the reference);
        raises :class:`server.interface.InvalidComparison` for a count outside 2 to
        ``server.schemas.COMPARE_MAX_SESSIONS``, a repeated id or bad labels, ``UnknownSession``
        for an unknown id."""
        from server.offline import compare

        ids = list(session_ids)
        compare.check_count(len(ids))
        if len(set(ids)) != len(ids):
            raise compare.CompareError("a session is named twice: compare distinct sessions")
        if labels is not None:
            labels = compare.check_labels(labels, len(ids))
        paths = [self.session_path(i) for i in ids]
        key = (tuple((str(p), FileVersionCache.version(p)) for p in paths), tuple(labels) if labels is not None else None)
        with self._comparisons_lock:
            if key in self._comparisons:
                self._comparisons.move_to_end(key)
                return DoneJob(self._comparisons[key])

        def keep(comparison: dict) -> dict:
            with self._comparisons_lock:
                self._comparisons[key] = comparison
                while len(self._comparisons) > COMPARISONS_KEPT:
                    self._comparisons.popitem(last=False)
            return comparison

        return self.jobs.submit("comparison", ([str(p) for p in paths], labels), keep)

    def export_job(self, session_id: str, fmt: str) -> HeavyJob:
        from server.offline.export import FORMATS

        if fmt not in FORMATS:
            raise ValueError(f"unknown export format {fmt!r}: choose {', '.join(FORMATS)}")
        path = self.session_path(session_id)
        cache = self.sessions_dir / ".exports"
        cache.mkdir(exist_ok=True)
        out = cache / f"{path.stem}.{fmt}"
        if out.exists() and out.stat().st_mtime_ns >= path.stat().st_mtime_ns:
            return DoneJob(out)
        tmp = cache / f".{path.stem}.{fmt}.{uuid.uuid4().hex[:8]}.tmp"

        def place(_value) -> Path:
            os.replace(tmp, out)
            return out

        job = self.jobs.submit("export", (str(path), fmt, str(tmp)), place)
        return _CleanupJob(job, tmp)

    def session_analysis(self, session_id: str) -> dict:
        return self.analysis_job(session_id).result()

    def session_comparison(self, session_ids: list[str], labels: list[str] | None = None) -> dict:
        return self.comparison_job(session_ids, labels).result()

    def session_export(self, session_id: str, fmt: str) -> Path:
        return self.export_job(session_id, fmt).result()


class _CleanupJob:
    """A job whose temporary output file is removed when it fails or is cancelled."""

    def __init__(self, job: ProcessJob, tmp: Path):
        self.job, self.tmp = job, tmp

    @property
    def pid(self) -> int | None:
        return self.job.pid

    def poll(self) -> bool:
        return self.job.poll()

    def wait(self, timeout_s: float | None = None) -> bool:
        return self.job.wait(timeout_s)

    def result(self) -> Any:
        try:
            return self.job.result()
        finally:
            self.tmp.unlink(missing_ok=True)

    def cancel(self) -> None:
        self.job.cancel()
        self.tmp.unlink(missing_ok=True)


# ------------------------------------------------------------------------------------------
# The child process
# ------------------------------------------------------------------------------------------

def _task_analysis(path: str) -> dict:
    from server.offline import analyze

    return analyze.summary(Path(path))


def _task_comparison(paths: list[str], labels: list[str] | None) -> dict:
    from server.offline import compare

    return compare.summary([Path(p) for p in paths], labels)


def _task_export(path: str, fmt: str, out: str) -> None:
    from server.offline.export import export

    export(Path(path), fmt, Path(out))


_TASKS = {"analysis": _task_analysis, "comparison": _task_comparison, "export": _task_export}


def _child_main(argv: list[str]) -> int:
    request = json.loads(argv[0])
    limit = int(request.get("memory_limit_bytes") or 0)
    if limit > 0:
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    if request.get("nice"):
        os.nice(int(request["nice"]))
    try:
        outcome = ("ok", _TASKS[request["task"]](*request["args"]))
    except MemoryError as exc:
        outcome = ("memory", str(exc))
    except ValueError as exc:
        outcome = ("value", str(exc))
    except Exception as exc:  # noqa: BLE001 — reported to the parent with its type
        outcome = ("error", f"{type(exc).__name__}: {exc}")
    tmp = request["result"] + ".tmp"
    with open(tmp, "wb") as f:
        pickle.dump(outcome, f)
    os.replace(tmp, request["result"])
    return 0


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1:]))
