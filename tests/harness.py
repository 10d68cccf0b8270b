"""Test and benchmark harness (not product code): the app in a child process, and the RSS of a
process tree.

:class:`ServerProcess` runs ``ThriftyApp`` in a child process for the fault tests
(tests/test_faults_crash.py) and the soak (bench/soak.py, which puts tests/ on ``sys.path``): a
:class:`~app.server.ServeConfig` the CLI cannot express (tiny prepared policies, forced
thresholds), which can be SIGKILLed and restarted.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from dataclasses import asdict
from pathlib import Path
from typing import Any

from app.bot import BotError

log = logging.getLogger(__name__)
HERE = Path(__file__).resolve().parent


def proc_tree_rss_kb(pid: int) -> dict[int, int]:
    """RSS (kB) of ``pid`` and all its descendants, read from /proc."""
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            ppid = int(stat[stat.rindex(")") + 2 :].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        children.setdefault(ppid, []).append(int(d.name))
    out: dict[int, int] = {}
    todo = [pid]
    while todo:
        p = todo.pop()
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    out[p] = int(line.split()[1])
                    break
        except OSError:
            continue
        todo.extend(children.get(p, []))
    return out


def _serve_config_to_json(cfg: Any) -> str:
    d = asdict(cfg)
    for k in ("study", "cache"):
        if d[k] is not None:
            d[k] = str(d[k])
    d["prepare"]["algorithms"] = list(d["prepare"]["algorithms"])
    return json.dumps(d)


def _serve_config_from_json(text: str) -> Any:
    from app.prepare import PrepareConfig
    from app.server import ServeConfig

    d = json.loads(text)
    for k in ("study", "cache"):
        if d[k] is not None:
            d[k] = Path(d[k])
    d["prepare"] = PrepareConfig(**{**d["prepare"], "algorithms": tuple(d["prepare"]["algorithms"])})
    return ServeConfig(**d)


def serve_child_main(config_json: str) -> int:
    """Entry point of :class:`ServerProcess`'s child: ``ThriftyApp(cfg).run()``."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    for noisy in ("websockets", "viser", "httpx", "thrifty.bridge.ws"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    from app.server import ThriftyApp

    def on_term(_sig: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    import faulthandler

    signal.signal(signal.SIGTERM, on_term)
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # ServerProcess.stop: where did it hang?
    return ThriftyApp(_serve_config_from_json(config_json)).run()


class ServerProcess:
    """``ThriftyApp`` in a child process (its own session: :meth:`kill` takes the whole group
    down only when asked). Output goes to ``log_path``."""

    def __init__(self, cfg: Any, log_path: Path, *, nice: int = 0) -> None:
        self.cfg = cfg
        self.log_path = Path(log_path)
        self.nice = nice
        self.proc: subprocess.Popen | None = None

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def start(self) -> ServerProcess:
        root = Path(__file__).resolve().parents[1]
        path = os.pathsep.join([str(root), str(HERE), os.environ.get("PYTHONPATH", "")])
        env = dict(os.environ, PYTHONPATH=path)
        cmd = [
            sys.executable,
            "-c",
            "import sys; from harness import serve_child_main; sys.exit(serve_child_main(sys.argv[1]))",
            _serve_config_to_json(self.cfg),
        ]
        if self.nice:
            cmd = ["nice", "-n", str(int(self.nice))] + cmd
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            cmd, cwd=root, env=env, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True
        )
        return self

    def wait_ready(self, timeout: float = 600.0) -> None:
        """Until the bridge answers (it starts once the policies and simulators are up)."""
        url = f"http://127.0.0.1:{self.cfg.bridge_port}/bridge.js"
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise BotError(f"the server exited with {self.proc.returncode}; see {self.log_path}")
            try:
                with urllib.request.urlopen(url, timeout=2) as resp:
                    if resp.status == 200:
                        time.sleep(1.0)  # the controller comes right after the bridge
                        return
            except (urllib.error.URLError, OSError):
                pass
            time.sleep(0.5)
        raise BotError(f"the server did not get ready within {timeout:g} s; see {self.log_path}")

    def kill(self, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to the server process only (its workers must notice by themselves)."""
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, sig)
            self.proc.wait(30)

    def stop(self, timeout: float = 30.0) -> int | None:
        """Ctrl-C the server, then make sure its whole process group is gone."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                log.warning(
                    "the server did not stop within %.0f s; its threads are in %s", timeout, self.log_path
                )
                try:
                    os.kill(self.proc.pid, signal.SIGUSR1)  # faulthandler: every thread's stack
                    time.sleep(2.0)
                except ProcessLookupError:
                    pass
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        if self.proc.poll() is None:
            self.proc.wait(10)
        self._log.close()
        return self.proc.returncode
