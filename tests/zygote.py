"""A fork server for the tests' command-line runs: the docs' pages run some 50
``drake-mfc`` commands and ``python`` blocks, and each fresh interpreter spends
3 to 4.5 CPU seconds importing torch, pydrake, scipy and the package before it
does any work. One server per test process imports them once; each command is
a ``fork`` of it that then runs exactly what ``python -m drake_mfc ARGS`` (or
``python SCRIPT``) runs, in the caller's folder, environment and standard
streams (passed over a Unix socket), and exits with its code.

    client:  python3 -S tests/zygote.py SOCKET -m drake_mfc ARGS...   (or SCRIPT ARGS...)

The client falls back to a fresh interpreter when no server answers, so a
command never depends on it; ``DRAKE_MFC_TEST_ZYGOTE=0`` turns it off for a
run (every command then starts fresh, as a user's does). What a fresh process
differs in, and why it does not matter here: modules imported before the
command's environment is applied read their settings at import (the server
sets the tests' one-thread settings and ``MPLBACKEND=Agg``; matplotlib itself
is not preloaded), and the server starts no thread before it forks (torch's and
numba's thread pools start on first use, in the child). Tests that check what
a fresh process imports run without it."""
from __future__ import annotations

import os
import socket
import struct
import sys

#: what the server imports before it forks: the heavy libraries every command pays for
PRELOAD = ("numpy", "scipy.optimize", "scipy.stats", "yaml", "torch", "gymnasium", "mcap.reader", "mcap.writer",
           "pydrake.systems.framework", "pydrake.systems.analysis", "pydrake.systems.primitives", "cflib.crazyflie",
           "tqdm.auto", "drake_mfc.cli", "drake_mfc.env.swarm", "drake_mfc.learn.ppo", "drake_mfc.diagram.builder",
           "drake_mfc.flight.planning.plan", "drake_mfc.flight.lab.upload", "drake_mfc.flight.twin.emulator")


# -- the client: standard library only, started with python -S -------------------------------------------
def client(path: str, args: list[str]) -> int:
    import json
    import signal

    req = json.dumps({"args": args, "cwd": os.getcwd(), "env": dict(os.environ)}).encode()
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        s.settimeout(5.0)
        s.connect(path)
        socket.send_fds(s, [struct.pack("<Q", len(req)) + req], [0, 1, 2])
        s.settimeout(None)
        pid = struct.unpack("<i", _exactly(s, 4))[0]
    except (OSError, struct.error):
        s.close()
        os.execv(sys.executable, [sys.executable] + args)        # no server: a fresh interpreter
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda n, _f: os.kill(pid, n))
    try:
        return struct.unpack("<i", _exactly(s, 4))[0]
    except (OSError, struct.error):
        return 1                                                   # the command died without a code


def _exactly(s: socket.socket, n: int) -> bytes:
    out = b""
    while len(out) < n:
        chunk = s.recv(n - len(out))
        if not chunk:
            raise OSError("closed")
        out += chunk
    return out


# -- the server ------------------------------------------------------------------------------------------
def serve(path: str) -> None:
    import importlib
    import signal

    for name in PRELOAD:
        importlib.import_module(name)
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(path + ".tmp")
    srv.listen(64)
    srv.settimeout(0.5)
    os.rename(path + ".tmp", path)                                 # ready only once it listens
    # SIGTERM: stop accepting, wait for the commands running, exit; their CPU time then counts in the
    # test process's (it waits for this one), as a fresh interpreter's would
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    parent = os.getppid()
    try:
        while os.getppid() == parent:                              # its test process gone (Ctrl-C, killed): stop
            _reap(block=False)
            try:
                conn, _ = srv.accept()
            except socket.timeout:
                continue
            conn.settimeout(None)
            if os.fork() == 0:
                srv.close()
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
                _run(conn)                                         # never returns
            conn.close()
    finally:
        srv.close()
        for leftover in (path, path + ".tmp"):                    # its socket folder goes with it
            try:
                os.unlink(leftover)
            except OSError:
                pass
        try:
            os.rmdir(os.path.dirname(path))
        except OSError:
            pass
        _reap(block=True)


def _reap(block: bool) -> None:
    while True:
        try:
            pid, _ = os.waitpid(-1, 0 if block else os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return


def _run(conn: socket.socket) -> None:
    import atexit
    import json
    import runpy
    import threading
    import traceback

    data, fds, _, _ = socket.recv_fds(conn, 1 << 16, 3)
    n = struct.unpack("<Q", data[:8])[0]
    data = data[8:]
    while len(data) < n:
        data += conn.recv(n - len(data))
    req = json.loads(data)
    for i, fd in enumerate(fds):
        os.dup2(fd, i)
        os.close(fd)
    os.chdir(req["cwd"])
    os.environ.clear()
    os.environ.update(req["env"])
    for stream in (sys.stdout, sys.stderr):
        stream.reconfigure(line_buffering=stream.isatty())
    conn.sendall(struct.pack("<i", os.getpid()))

    def orphaned():                                                # the caller went away (killed, timed out)
        try:
            conn.recv(1)
        except OSError:
            pass
        os._exit(1)

    threading.Thread(target=orphaned, daemon=True).start()
    args = req["args"]
    code = 0
    try:
        if args[:1] == ["-m"]:
            sys.argv = [args[1]] + args[2:]
            sys.path[0] = os.getcwd()
            runpy.run_module(args[1], run_name="__main__", alter_sys=True)
        else:
            sys.argv = list(args)
            sys.path[0] = os.path.dirname(os.path.abspath(args[0]))
            runpy.run_path(args[0], run_name="__main__")
    except SystemExit as e:
        if e.code is None:
            code = 0
        elif isinstance(e.code, int):
            code = e.code
        else:
            print(e.code, file=sys.stderr)
            code = 1
    except BaseException:
        traceback.print_exc()
        code = 1
    try:
        atexit._run_exitfuncs()
        sys.stdout.flush()
        sys.stderr.flush()
    finally:
        try:
            conn.sendall(struct.pack("<i", code))
        finally:
            os._exit(code)


# -- the tests' side -----------------------------------------------------------------------------------
_server = None


def socket_path() -> str | None:
    """This test process's server (started on first use), or None where it is turned off."""
    global _server
    if os.environ.get("DRAKE_MFC_TEST_ZYGOTE", "1") == "0" or not hasattr(socket, "send_fds"):
        return None
    if _server is None:
        import atexit
        import subprocess
        import tempfile
        import time

        folder = tempfile.mkdtemp(prefix="drake-mfc-zygote-")
        path = os.path.join(folder, "sock")
        env = {**os.environ, "MPLBACKEND": "Agg"}
        proc = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--serve", path], env=env,
                                stdin=subprocess.DEVNULL)
        def stop():
            proc.terminate()
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()

        atexit.register(stop)
        t_end = time.monotonic() + 120
        while not os.path.exists(path):
            if proc.poll() is not None or time.monotonic() > t_end:
                proc.kill()
                _server = ""
                return None
            time.sleep(0.05)
        _server = path
    return _server or None


def command(args: list[str]) -> list[str]:
    """The argv that runs ``python ARGS`` through the server (a fresh ``python`` where it is off)."""
    path = socket_path()
    if path is None:
        return [sys.executable] + list(args)
    return [sys.executable, "-S", os.path.abspath(__file__), path] + list(args)


if __name__ == "__main__":
    if sys.argv[1] == "--serve":
        serve(sys.argv[2])
    else:
        sys.exit(client(sys.argv[1], sys.argv[2:]))
