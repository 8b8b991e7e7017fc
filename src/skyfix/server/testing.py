"""Helpers to run a real server process in tests (loopback only, random free ports).

Used by skyfix's own tests and meant for tests of pages added on top of the server::

    with ServerProcess(tmp_path / "data") as srv:
        token = srv.add_token("A")
        httpx.get(srv.url + "/api/v1/sites", headers=srv.auth(token))
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

__all__ = ["free_port", "ServerProcess", "segment_files_ok"]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    """``skyfix server --data DIR --port P`` as a subprocess; :meth:`kill`, :meth:`start`."""

    def __init__(self, data_dir: Path, port: int | None = None, *, args=(),
                 startup_timeout_s: float = 30.0):
        self.data_dir = Path(data_dir)
        self.port = port or free_port()
        self.args = list(args)
        self.startup_timeout_s = startup_timeout_s
        self.proc: subprocess.Popen | None = None
        self.log_path = self.data_dir.parent / f"server-{self.port}.log"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> "ServerProcess":
        import httpx

        self.data_dir.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "skyfix", "server", "--data", str(self.data_dir),
             "--host", "127.0.0.1", "--port", str(self.port), *self.args],
            stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        log.close()
        deadline = time.monotonic() + self.startup_timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}: "
                                   f"{self.log_path.read_text()[-2000:]}")
            try:
                if httpx.get(self.url + "/api/v1/health", timeout=1.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        self.kill()
        raise RuntimeError(f"server did not start within {self.startup_timeout_s} s")

    def kill(self) -> None:
        """SIGKILL (a crash, not a clean stop)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=10)
        self.proc = None

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self.proc = None

    def add_token(self, site: str, admin: bool = False, cli: bool = False) -> str:
        """A new token, through the catalogue (or ``skyfix server tokens add`` with cli)."""
        if cli:
            cmd = [sys.executable, "-m", "skyfix", "server", "tokens", "add", site, "--data",
                   str(self.data_dir)] + (["--admin"] if admin else [])
            out = subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=True)
            return out.stdout.strip().splitlines()[-1]
        from skyfix.server.catalogue import open_catalogue

        self.data_dir.mkdir(parents=True, exist_ok=True)
        cat = open_catalogue(self.data_dir)
        try:
            return cat.add_token("admin" if admin else "site", None if admin else site,
                                 site if admin else None)[1]
        finally:
            cat.close()

    @staticmethod
    def auth(token: str) -> dict:
        return {"Authorization": f"Bearer {token}"}

    def __enter__(self) -> "ServerProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def segment_files_ok(data_dir: Path, site: str, files: list[dict]) -> bool:
    """True when every file of a manifest is on the server's disk with its SHA-256."""
    import hashlib

    for f in files:
        p = Path(data_dir) / "sites" / site / "segments" / f["name"]
        if not p.is_file() or hashlib.sha256(p.read_bytes()).hexdigest() != f["sha256"]:
            return False
    return True
