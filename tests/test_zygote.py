"""The tests' fork server (tests/zygote.py) leaves nothing behind when its test
process goes away without stopping it (Ctrl-C of pytest, a killed worker)."""
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

ZYGOTE = Path(__file__).with_name("zygote.py")


@pytest.mark.long(15)
def test_the_server_stops_and_removes_its_socket_folder_when_its_test_process_dies():
    folder = tempfile.mkdtemp(prefix="drake-mfc-zygote-test-")
    path = os.path.join(folder, "sock")
    # a stand-in for a test process: starts the server, says its pid, then waits to be killed
    parent = subprocess.Popen([sys.executable, "-c", (
        "import subprocess, sys, time\n"
        f"p = subprocess.Popen([sys.executable, {str(ZYGOTE)!r}, '--serve', {path!r}], stdin=subprocess.DEVNULL)\n"
        "print(p.pid, flush=True)\n"
        "time.sleep(600)\n")], stdout=subprocess.PIPE, text=True)
    server = int(parent.stdout.readline())
    try:
        t_end = time.monotonic() + 120
        while not os.path.exists(path):
            assert time.monotonic() < t_end, "the server never listened"
            time.sleep(0.1)
        parent.send_signal(signal.SIGKILL)                      # the test process gone, no atexit
        parent.wait(5)
        t_end = time.monotonic() + 10
        while _alive(server) and time.monotonic() < t_end:
            time.sleep(0.1)
        assert not _alive(server), "the server outlived its test process"
        assert not os.path.exists(folder), os.listdir(folder)
    finally:
        if _alive(server):
            os.kill(server, signal.SIGKILL)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"                  # a zombie (reaped by init later) is gone
    except FileNotFoundError:
        return False
