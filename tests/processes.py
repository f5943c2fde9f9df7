"""Finding the processes a test started, and whether they are gone."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

from shared.zenoh_session import STACKS_SIGNAL, STACKS_WAIT_S


def children(pid: int) -> list[int]:
    """The direct children of a live process."""
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def processes_mentioning(text: str) -> list[int]:
    """Live processes whose command line contains `text`."""
    found = []
    for pid in os.listdir("/proc"):
        if pid.isdigit():
            try:
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
            except OSError:
                continue
            if text in cmdline and int(pid) != os.getpid():
                found.append(int(pid))
    return found


def still_running(pids: list[int], within: float) -> list[int]:
    """Those of `pids` still running (neither gone nor a zombie) after waiting up to `within` s."""
    deadline = time.monotonic() + within
    while True:
        alive = []
        for pid in pids:
            try:
                if Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z":
                    alive.append(pid)
            except OSError:
                pass
        if not alive or time.monotonic() >= deadline:
            return alive
        time.sleep(0.1)


def terminate(proc, timeout: float) -> tuple[str, str]:
    """SIGTERM a command and wait for it (at most `timeout` s).  One still running then
    is asked where its threads are (`STACKS_SIGNAL`: a node prints them) and killed;
    `subprocess.TimeoutExpired` then carries what it printed.  Returns its (stdout, stderr)."""
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired as e:
        proc.send_signal(STACKS_SIGNAL)
        try:
            out, err = proc.communicate(timeout=STACKS_WAIT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
        raise subprocess.TimeoutExpired(e.cmd, e.timeout, output=out, stderr=err) from None
