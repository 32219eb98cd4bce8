"""Start ``python -m rig_emulator`` as a child process and learn its port (tests, benchmarks)."""

from __future__ import annotations

import os
import re
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

from hardware_bridge.link import KEY_FILE_ENV

REPO = Path(__file__).resolve().parent.parent
_LISTENING = re.compile(r"listening on ([\d.]+):(\d+), run (0x[0-9a-f]+)")


class EmulatorProcess:
    """A running emulator; ``with EmulatorProcess("--loss", "0.05") as rig: rig.port``.

    ``key_file``: the rig's key, handed over in the environment (never the command line);
    None: the caller's environment as it is.
    """

    def __init__(self, *args: str, port: int = 0, startup_timeout_s: float = 30.0,
                 key_file: str | os.PathLike | None = None) -> None:
        self.args = ["--port", str(port), *args]
        self.startup_timeout_s = startup_timeout_s
        self.key_file = key_file
        self.proc: subprocess.Popen | None = None
        self.host = "127.0.0.1"
        self.port = 0
        self.run_id = 0

    def start(self) -> EmulatorProcess:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        if self.key_file is not None:
            env[KEY_FILE_ENV] = str(self.key_file)
        self.proc = subprocess.Popen([sys.executable, "-m", "rig_emulator", *self.args], cwd=REPO, env=env,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + self.startup_timeout_s
        while time.monotonic() < deadline:
            ready = select.select([self.proc.stdout], [], [], 0.1)[0]
            if ready:
                line = self.proc.stdout.readline()
                match = _LISTENING.search(line)
                if match:
                    self.host, self.port, self.run_id = match[1], int(match[2]), int(match[3], 16)
                    return self
            if self.proc.poll() is not None:
                raise RuntimeError(f"rig_emulator exited {self.proc.returncode}: {self.proc.stderr.read()}")
        self.stop()
        raise RuntimeError("rig_emulator did not start in time")

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGTERM (clean stop: stats and record written), then SIGKILL if it hangs."""
        if self.proc is None:
            return 0
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)
        self.proc.stdout.close()
        self.proc.stderr.close()
        return self.proc.returncode

    def __enter__(self) -> EmulatorProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
