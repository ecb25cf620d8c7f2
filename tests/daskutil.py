"""A real Dask cluster for tests: ``dask scheduler`` and ``dask worker`` processes on 127.0.0.1.

Every server binds to 127.0.0.1 on a port the OS picks, the dashboard included (Dask's HTTP
server listens on all interfaces unless told where, even with ``--no-dashboard``). Workers
run without a nanny, one thread each, so that killing one is final. Waits are on what the
cluster reports (the scheduler file written, the workers registered), bounded by generous
deadlines that only a broken cluster reaches.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
START_S = 90.0  # a process start-up on a busy 2-core machine takes seconds, not minutes


def env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of a cluster process: this checkout first on PYTHONPATH."""
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [e.get("PYTHONPATH")])])
    e.update(extra or {})
    return e


def wait_for(what: str, condition: Callable[[], object], timeout_s: float = START_S) -> object:
    """Poll ``condition`` until it is truthy (its value), or fail naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(0.05)


@dataclass
class Cluster:
    address: str
    tmp: Path
    scheduler: subprocess.Popen
    workers: dict[str, subprocess.Popen] = field(default_factory=dict)  # address -> process
    _logs: list = field(default_factory=list)
    _client: object = None

    @property
    def client(self):
        """The tests' own client of the scheduler (the sweeps under test bring theirs)."""
        if self._client is None:
            from distributed import Client

            self._client = Client(self.address, set_as_default=False)
        return self._client

    def start_worker(self, name: str, *extra: str, env_extra: dict | None = None) -> str:
        """A ``dask worker`` joined to the scheduler; its address once it is registered."""
        before = set(self.worker_addresses())
        log = (self.tmp / f"{name}.log").open("w")
        self._logs.append(log)
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "dask",
                "worker",
                self.address,
                "--host",
                "127.0.0.1",
                "--nthreads",
                "1",
                "--no-nanny",
                "--no-dashboard",
                "--dashboard-address",
                "127.0.0.1:0",
                "--name",
                name,
                "--local-directory",
                str(self.tmp / name),
                "--death-timeout",
                "60",
                *extra,
            ],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env(env_extra),
            cwd=self.tmp,
            start_new_session=True,
        )

        def joined():
            assert proc.poll() is None, (self.tmp / f"{name}.log").read_text()
            new = set(self.worker_addresses()) - before
            return new.pop() if new else None

        address = str(wait_for(f"worker {name} to join", joined))
        self.workers[address] = proc
        return address

    def worker_addresses(self) -> list[str]:
        return sorted(self.client.nthreads())

    def kill_worker(self, address: str) -> None:
        proc = self.workers.pop(address)
        proc.kill()
        proc.wait()

    def stop_worker(self, address: str) -> None:
        _stop(self.workers.pop(address))
        wait_for(f"{address} to leave", lambda: address not in self.worker_addresses())

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
        for proc in [*self.workers.values(), self.scheduler]:
            _stop(proc)
        self.workers.clear()
        for log in self._logs:
            log.close()


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@contextlib.contextmanager
def cluster(
    tmp: Path, n_workers: int = 2, *, scheduler_env: dict[str, str] | None = None
) -> Iterator[Cluster]:
    """A scheduler and ``n_workers`` workers on 127.0.0.1; everything stopped afterwards."""
    tmp.mkdir(parents=True, exist_ok=True)
    file = tmp / "scheduler.json"
    file.unlink(missing_ok=True)  # a killed scheduler leaves its file behind
    log = (tmp / "scheduler.log").open("w")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "dask",
            "scheduler",
            "--host",
            "127.0.0.1",
            "--port",
            "0",
            "--no-dashboard",
            "--dashboard-address",
            "127.0.0.1:0",
            "--scheduler-file",
            str(file),
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        env=env(scheduler_env),
        cwd=tmp,
        start_new_session=True,
    )
    c = None
    try:

        def address():
            assert proc.poll() is None, (tmp / "scheduler.log").read_text()
            with contextlib.suppress(FileNotFoundError, json.JSONDecodeError):
                return json.loads(file.read_text())["address"]
            return None

        c = Cluster(address=str(wait_for("the scheduler file", address)), tmp=tmp, scheduler=proc)
        c._logs.append(log)
        for i in range(n_workers):
            c.start_worker(f"w{i}")
        yield c
    finally:
        if c is not None:
            c.close()
        else:
            _stop(proc)
            log.close()
