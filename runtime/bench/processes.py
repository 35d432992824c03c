"""The bench's child processes, pinned to its CPUs, and what /proc says about them: CPU seconds, peak
memory, and how busy the machine was outside them."""

from __future__ import annotations

import os
import re
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

from quadnet.runtime.core.errors import QuadnetError

CLK_TCK = os.sysconf("SC_CLK_TCK")


def pin(pid: int, cpus: tuple[int, ...]) -> None:
    os.sched_setaffinity(pid, cpus)


def proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a live process (all its threads), from /proc/PID/stat."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def proc_peak_rss_mb(pid: int) -> float:
    """Peak resident set size (VmHWM) of a live process, MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise QuadnetError(f"/proc/{pid}/status has no VmHWM")


def machine_busy_s() -> float:
    """CPU seconds all CPUs spent busy since boot (/proc/stat: user nice system irq softirq steal)."""
    parts = Path("/proc/stat").read_text().splitlines()[0].split()
    user, nice, system, _idle, _iowait, irq, softirq, steal = (int(x) for x in parts[1:9])
    return (user + nice + system + irq + softirq + steal) / CLK_TCK


def own_cpu_s() -> float:
    """CPU seconds of this process and of its children that have been waited for."""
    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        r = resource.getrusage(who)
        total += r.ru_utime + r.ru_stime
    return total


class Child:
    """A Python child process (``python -u -m MODULE ...``), its output in files, pinned to ``cpus``; with
    ``cwd`` run there, on that checkout's code (``-m`` puts the working directory first on the path)."""

    def __init__(
        self,
        name: str,
        module_args: list[str],
        workdir: Path,
        cpus: tuple[int, ...],
        cwd: Path | None = None,
    ) -> None:
        self.name = name
        self.err_path = workdir / f"{name}.err"
        self._out = open(workdir / f"{name}.out", "w")  # closed in wait()
        self._err = open(self.err_path, "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-u", "-m", *module_args], stdout=self._out, stderr=self._err, cwd=cwd
        )
        pin(self.proc.pid, cpus)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def lines(self) -> list[str]:
        return self.err_path.read_text(errors="replace").splitlines()

    def tail(self, n: int = 5) -> str:
        return "\n".join(self.lines()[-n:])

    def wait_line(self, pattern: str, timeout_s: float) -> re.Match[str]:
        """The last stderr line matching ``pattern``, waiting for one up to ``timeout_s``."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in reversed(self.lines()):
                m = regex.search(line)
                if m:
                    return m
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise QuadnetError(
            f"bench: {self.name} did not print {pattern!r} in {timeout_s:.0f} s:\n{self.tail()}"
        )

    def wait(self, timeout_s: float) -> int:
        try:
            rc = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired as exc:
            self.kill()
            raise QuadnetError(f"bench: {self.name} did not finish within {timeout_s:.0f} s") from exc
        finally:
            self._out.close()
            self._err.close()
        return rc

    def stop(self, timeout_s: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        return self.wait(timeout_s)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
