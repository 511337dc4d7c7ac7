"""Shared helpers for the rsd integration tests.

Real processes, real sockets, a real SQLite file: each test starts its own rsdd (with the
simulated camera) in a temporary directory, talks JSON-RPC 2.0 to it over its Unix socket
(RpcClient) or through rsdctl (rsdctl()), and inspects the database with sqlite3.

Environment:
  RSD_BUILD_DIR   the meson build directory (rsdd is $RSD_BUILD_DIR/daemon/rsdd, rsdctl is
                  $RSD_BUILD_DIR/client/rsdctl); default: $RSD_SOURCE_DIR/build
  RSD_SOURCE_DIR  the source tree; default: two levels above this file
  RSD_TEST_VERBOSE=1  print the daemon logs even when a test passes
  RSD_TEST_KEEP=1     keep the temporary directories
"""
import sys

sys.dont_write_bytecode = True

import collections
import ctypes
import errno
import faulthandler
import io
import json
import math
import os
import re
import shutil
import signal
import socket
import sqlite3
import struct
import subprocess
import tempfile
import threading
import time
import unittest

try:
    import numpy as np
    from PIL import Image
    HAVE_IMAGING = True
    IMAGING_ERROR = None
except ImportError as e:  # pragma: no cover
    np = None
    Image = None
    HAVE_IMAGING = False
    IMAGING_ERROR = str(e)

SKIP_EXIT = 77

SOURCE_DIR = os.path.abspath(os.environ.get("RSD_SOURCE_DIR")
                             or os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
BUILD_DIR = os.path.abspath(os.environ.get("RSD_BUILD_DIR") or os.path.join(SOURCE_DIR, "build"))
RSDD = os.path.join(BUILD_DIR, "daemon", "rsdd")
RSDCTL = os.path.join(BUILD_DIR, "client", "rsdctl")
PROTOCOL_MD = os.path.join(SOURCE_DIR, "proto", "PROTOCOL.md")
ERRORS_H = os.path.join(SOURCE_DIR, "proto", "errors.h")

VERBOSE = os.environ.get("RSD_TEST_VERBOSE") == "1"
KEEP = os.environ.get("RSD_TEST_KEEP") == "1"

# The small, fast mode every test uses.
W, H, FPS = 424, 240, 90

# proto/PROTOCOL.md "Errors"
PARSE_ERROR = -32700
INVALID_REQUEST = -32600
METHOD_NOT_FOUND = -32601
INVALID_PARAMS = -32602
INTERNAL_ERROR = -32603
NOT_FOUND = -32001
BUSY = -32002
NO_CAMERA = -32003
STORAGE = -32004
INVALID_STATE = -32005
TOO_LARGE = -32006
UNSUPPORTED_MODE = -32007
CANCELLED = -32008
SHUTTING_DOWN = -32009
TOO_MANY_CLIENTS = -32010

ERROR_NAMES = {
    PARSE_ERROR: "parse_error",
    INVALID_REQUEST: "invalid_request",
    METHOD_NOT_FOUND: "method_not_found",
    INVALID_PARAMS: "invalid_params",
    INTERNAL_ERROR: "internal_error",
    NOT_FOUND: "not_found",
    BUSY: "busy",
    NO_CAMERA: "no_camera",
    STORAGE: "storage",
    INVALID_STATE: "invalid_state",
    TOO_LARGE: "too_large",
    UNSUPPORTED_MODE: "unsupported_mode",
    CANCELLED: "cancelled",
    SHUTTING_DOWN: "shutting_down",
    TOO_MANY_CLIENTS: "too_many_clients",
}

ISO8601_RE = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z$")

# Timeouts only keep a broken daemon from hanging the suite; nothing asserts on speed.
T_START = 20.0
T_RPC = 20.0
T_RECORD = 60.0


# --------------------------------------------------------------------------- plumbing

def require_imaging():
    if not HAVE_IMAGING:
        print("SKIP: numpy/PIL missing (%s); install python3-numpy python3-pil" % IMAGING_ERROR,
              file=sys.stderr)
        sys.exit(SKIP_EXIT)


def main(needs_imaging=True, watchdog_s=None):
    """Entry point of each test program."""
    if needs_imaging:
        require_imaging()
    missing = [p for p in (RSDD, RSDCTL) if not os.access(p, os.X_OK)]
    if missing:
        print("FAIL: not built: %s (RSD_BUILD_DIR=%s)" % (", ".join(missing), BUILD_DIR),
              file=sys.stderr)
        sys.exit(1)
    # Last resort against a hang (before meson's own timeout): dump the stacks, exit non-zero.
    if watchdog_s is None:
        watchdog_s = float(os.environ.get("RSD_TEST_WATCHDOG_S", "110"))
    if watchdog_s > 0:
        faulthandler.dump_traceback_later(watchdog_s, exit=True)
    unittest.main(verbosity=2)


def _tmpbase():
    base = tempfile.gettempdir()
    # AF_UNIX paths are limited to 107 bytes.
    if len(base) > 60:
        base = "/tmp"
    return base


_libc = None


def _child_setup():
    """preexec_fn: the child dies with the test program (no orphaned daemons)."""
    global _libc
    try:
        if _libc is None:
            _libc = ctypes.CDLL(None, use_errno=True)
        _libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG
    except Exception:
        pass


def poll_until(fn, timeout=T_RPC, interval=0.05, what="condition"):
    """Calls fn() until it returns a true value and returns that; AssertionError on timeout
    (the timeout only stops a hang)."""
    deadline = time.monotonic() + timeout
    last = None
    while True:
        last = fn()
        if last:
            return last
        if time.monotonic() > deadline:
            raise AssertionError("timed out after %.0f s waiting for %s (last: %r)"
                                 % (timeout, what, last))
        time.sleep(interval)


# --------------------------------------------------------------------------- sd_notify

class NotifyListener:
    """An AF_UNIX datagram socket for $NOTIFY_SOCKET that records every assignment."""

    def __init__(self, path):
        self.path = path
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.sock.settimeout(0.1)
        self.lines = []            # every "KEY=value" received, in order
        self.datagrams = []
        self.cond = threading.Condition()
        self._stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _take(self, data):
        text = data.decode("utf-8", "replace")
        with self.cond:
            self.datagrams.append(text)
            self.lines.extend(l for l in text.split("\n") if l)
            self.cond.notify_all()

    def _run(self):
        while True:
            try:
                data = self.sock.recv(65536)
            except socket.timeout:
                if self._stop:
                    break
                continue
            except OSError:
                break
            self._take(data)
        # drain what is left
        try:
            self.sock.setblocking(False)
            while True:
                self._take(self.sock.recv(65536))
        except (BlockingIOError, OSError):
            pass

    def has(self, line):
        with self.cond:
            return line in self.lines

    def wait_for(self, line, timeout, alive=None):
        """Waits until `line` was received; returns True, or False on timeout or when
        alive() turns false (the process died) and the line did not come."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while line not in self.lines:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                if alive is not None and not alive():
                    self.cond.wait(0.2)  # a datagram sent just before exiting
                    return line in self.lines
                self.cond.wait(min(remaining, 0.1))
            return True

    def close(self):
        self._stop = True
        self.thread.join(5)
        try:
            self.sock.close()
        except OSError:
            pass
        try:
            os.unlink(self.path)
        except OSError:
            pass


# --------------------------------------------------------------------------- daemon

class DaemonError(AssertionError):
    pass


class Daemon:
    """One rsdd in its own temporary directory: socket, database, notify socket, log."""

    def __init__(self, extra_args=(), model="D435", seed=1, width=W, height=H, fps=FPS,
                 socket_activation=False, verbose=True, workdir=None, env=None):
        self.dir = workdir or tempfile.mkdtemp(prefix="rsdit-", dir=_tmpbase())
        self.sock = os.path.join(self.dir, "rsd.sock")
        self.db = os.path.join(self.dir, "rsd.db")
        self.notify_path = os.path.join(self.dir, "notify.sock")
        self.log_path = os.path.join(self.dir, "rsdd.log")
        self.extra_args = list(extra_args)
        self.extra_env = dict(env or {})
        self.model, self.seed = model, seed
        self.width, self.height, self.fps = width, height, fps
        self.socket_activation = socket_activation
        self.verbose = verbose
        self.proc = None
        self.notify = None
        self.returncode = None
        self.activation_client = None   # socket activation: the connection that started it
        self.starts = 0

    # -- command line
    def command(self):
        cmd = []
        if self.socket_activation:
            sa = shutil.which("systemd-socket-activate") or "/usr/bin/systemd-socket-activate"
            cmd += [sa, "-l", self.sock, "--fdname=rpc", "-E", "NOTIFY_SOCKET"]
        cmd.append(RSDD)
        if not self.socket_activation:
            cmd += ["--socket", self.sock]
        cmd += ["--db", self.db, "--camera", "sim"]
        if self.model:
            cmd += ["--sim-model", self.model]
        if self.seed is not None:
            cmd += ["--sim-seed", str(self.seed)]
        if self.width:
            cmd += ["--sim-width", str(self.width), "--sim-height", str(self.height),
                    "--sim-fps", str(self.fps)]
        if self.verbose:
            cmd.append("--verbose")
        cmd += self.extra_args
        return cmd

    @property
    def pid(self):
        return self.proc.pid if self.proc else None

    def alive(self):
        return self.proc is not None and self.proc.poll() is None

    def start(self, wait_ready=True, remove_stale_socket=True):
        """remove_stale_socket: unlink a socket file a killed daemon left behind, so that
        tests of other things do not depend on rsdd coping with it (tested on its own)."""
        assert not self.alive(), "already running"
        if self.notify:
            self.notify.close()
        self.notify = NotifyListener(self.notify_path)
        env = dict(os.environ)
        env["NOTIFY_SOCKET"] = self.notify_path
        for k in ("LISTEN_FDS", "LISTEN_PID", "LISTEN_FDNAMES", "WATCHDOG_USEC", "WATCHDOG_PID"):
            env.pop(k, None)
        env.update(self.extra_env)
        if not self.socket_activation and remove_stale_socket:
            try:
                os.unlink(self.sock)   # a stale socket file left by a killed daemon
            except FileNotFoundError:
                pass
        cmd = self.command()
        self.starts += 1
        with open(self.log_path, "ab") as f:
            f.write(("=== start #%d: %s\n" % (self.starts, " ".join(cmd))).encode())
        self._logf = open(self.log_path, "ab")
        self.returncode = None
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=self._logf,
                                     stderr=self._logf, env=env, preexec_fn=_child_setup,
                                     cwd=self.dir)
        if self.socket_activation:
            # systemd-socket-activate listens and starts the program on the first
            # connection, which the daemon then serves.
            poll_until(lambda: os.path.exists(self.sock) or not self.alive(), T_START,
                       what="systemd-socket-activate to listen on %s" % self.sock)
            if not self.alive():
                self._fail_start("systemd-socket-activate exited with %r" % self.proc.returncode)
            self.activation_client = RpcClient(self.sock)
        if wait_ready:
            self.wait_ready()
        return self

    def _fail_start(self, why):
        rc = self.proc.poll()
        if rc is None:
            self.proc.kill()
            self.proc.wait()
        raise DaemonError("rsdd did not start: %s\ncommand: %s\nlog:\n%s"
                          % (why, " ".join(self.command()), self.log()))

    def wait_ready(self, timeout=T_START):
        if not self.notify.wait_for("READY=1", timeout, alive=self.alive):
            if not self.alive():
                self._fail_start("exited with status %r before READY=1" % self.proc.returncode)
            self._fail_start("no READY=1 on $NOTIFY_SOCKET within %.0f s" % timeout)
        if not self.socket_activation and not os.path.exists(self.sock):
            self._fail_start("READY=1 sent but %s does not exist" % self.sock)

    def send_signal(self, sig):
        self.proc.send_signal(sig)

    def wait(self, timeout=T_START):
        try:
            self.returncode = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise DaemonError("rsdd did not exit within %.0f s; killed\nlog:\n%s"
                              % (timeout, self.log()))
        self._after_exit()
        return self.returncode

    def _after_exit(self):
        try:
            self._logf.close()
        except Exception:
            pass
        if self.activation_client:
            self.activation_client.close()
            self.activation_client = None
        if self.notify:
            # datagrams sent before exiting are already queued on our socket
            self.notify.close()

    def stop(self, sig=signal.SIGTERM, timeout=T_START):
        """Signals the daemon and returns its exit status."""
        if not self.alive():
            if self.proc is not None and self.returncode is None:
                self.returncode = self.proc.wait()
                self._after_exit()
            return self.returncode
        self.send_signal(sig)
        return self.wait(timeout)

    def kill(self):
        return self.stop(signal.SIGKILL)

    def restart(self, **kw):
        if self.alive():
            self.stop()
        return self.start(**kw)

    def notify_lines(self):
        return list(self.notify.lines) if self.notify else []

    def log(self):
        try:
            with open(self.log_path, "rb") as f:
                return f.read().decode("utf-8", "replace")
        except OSError:
            return "(no log)"

    def close(self):
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
            self._after_exit()
        elif self.proc is not None:
            self._after_exit()
        if self.notify:
            self.notify.close()

    def remove(self):
        if not KEEP:
            shutil.rmtree(self.dir, ignore_errors=True)

    # -- conveniences
    def client(self, timeout=T_RPC):
        return RpcClient(self.sock, timeout=timeout)

    def rsdctl(self, *args, **kw):
        return rsdctl(list(args), socket_path=self.sock, **kw)


# --------------------------------------------------------------------------- JSON-RPC client

class ConnectionClosed(Exception):
    pass


class RpcError(Exception):
    def __init__(self, response):
        self.response = response
        err = response.get("error") or {}
        self.code = err.get("code")
        self.message = err.get("message")
        self.data = err.get("data")
        self.name = self.data.get("name") if isinstance(self.data, dict) else None
        super().__init__("JSON-RPC error %r %r (%r): %s" % (self.code, self.name, self.message,
                                                             json.dumps(response)))


class RpcClient:
    """A minimal JSON-RPC 2.0 client over the daemon's Unix socket: newline-framed JSON,
    raw attachment bytes after a result line that lists attachments, notifications queued
    while waiting for a response."""

    def __init__(self, path, timeout=T_RPC, connect=True):
        self.path = path
        self.timeout = timeout
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.buf = bytearray()
        self.next_id = 1
        self.notifications = collections.deque()
        self.transcript = []   # (direction, bytes) of recent traffic, for failure messages
        self.closed = False
        if connect:
            self.sock.settimeout(timeout)
            self.sock.connect(path)

    # -- raw I/O
    def send_raw(self, data):
        self._note(">", data)
        self.sock.settimeout(self.timeout)
        self.sock.sendall(data)

    def send(self, obj):
        self.send_raw(json.dumps(obj, separators=(",", ":")).encode() + b"\n")

    def _note(self, d, data):
        self.transcript.append((d, bytes(data[:300])))
        del self.transcript[:-20]

    def _fill(self, deadline):
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise socket.timeout("timed out reading from rsdd")
        self.sock.settimeout(remaining)
        try:
            chunk = self.sock.recv(1 << 20)
        except ConnectionResetError:
            chunk = b""
        if not chunk:
            self.closed = True
            raise ConnectionClosed("rsdd closed the connection (%d bytes unread)" % len(self.buf))
        self.buf += chunk

    def read_line(self, timeout=None):
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            i = self.buf.find(b"\n")
            if i >= 0:
                line = bytes(self.buf[:i])
                del self.buf[:i + 1]
                self._note("<", line)
                return line
            self._fill(deadline)

    def read_exact(self, n, timeout=None):
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while len(self.buf) < n:
            self._fill(deadline)
        data = bytes(self.buf[:n])
        del self.buf[:n]
        return data

    def read_message(self, timeout=None):
        """The next message (blank lines skipped). A result listing attachments gets their
        bytes as msg['_attachments'] = [(meta, bytes), ...]."""
        while True:
            line = self.read_line(timeout)
            if line.strip() == b"":
                continue
            try:
                msg = json.loads(line)
            except ValueError as e:
                raise AssertionError("rsdd sent a line that is not JSON (%s): %r" % (e, line[:500]))
            if isinstance(msg, dict) and isinstance(msg.get("result"), dict) \
                    and "attachments" in msg["result"]:
                atts = []
                for meta in msg["result"]["attachments"]:
                    n = meta.get("nbytes")
                    if not isinstance(n, int) or n < 0:
                        raise AssertionError("attachment without a valid nbytes: %r" % meta)
                    atts.append((meta, self.read_exact(n, timeout)))
                msg["_attachments"] = atts
            return msg

    @staticmethod
    def is_notification(msg):
        return isinstance(msg, dict) and "method" in msg and "id" not in msg

    # -- requests
    def new_id(self):
        i = self.next_id
        self.next_id += 1
        return i

    def send_request(self, method, params=None, id=None):
        if id is None:
            id = self.new_id()
        req = {"jsonrpc": "2.0", "id": id, "method": method}
        if params is not None:
            req["params"] = params
        self.send(req)
        return id

    def wait_response(self, id, timeout=None):
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            msg = self.read_message(max(0.001, deadline - time.monotonic()))
            if self.is_notification(msg):
                self.notifications.append(msg)
                continue
            if not isinstance(msg, dict) or msg.get("id") != id:
                raise AssertionError("expected the response to id %r, got %r" % (id, msg))
            return msg

    def request(self, method, params=None, id=None, timeout=None):
        """Sends a request and returns the whole response object (result or error)."""
        id = self.send_request(method, params, id)
        return self.wait_response(id, timeout)

    def call(self, method, params=None, timeout=None):
        """Returns the result, raises RpcError for an error response."""
        resp = self.request(method, params, timeout=timeout)
        if "error" in resp:
            raise RpcError(resp)
        if "result" not in resp:
            raise AssertionError("response with neither result nor error: %r" % resp)
        return resp["result"]

    def call_with_attachments(self, method, params=None, timeout=None):
        resp = self.request(method, params, timeout=timeout)
        if "error" in resp:
            raise RpcError(resp)
        return resp["result"], resp.get("_attachments", [])

    # -- notifications
    def next_notification(self, timeout=None):
        if self.notifications:
            return self.notifications.popleft()
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            msg = self.read_message(max(0.001, deadline - time.monotonic()))
            if self.is_notification(msg):
                return msg
            raise AssertionError("unexpected response while waiting for a notification: %r" % msg)

    def collect_until(self, pred, timeout=T_RECORD):
        """Reads notifications until pred(msg) is true; returns all of them (the matching
        one last)."""
        deadline = time.monotonic() + timeout
        got = []
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError("timed out waiting for a notification; got %s"
                                     % summarize(got))
            try:
                msg = self.next_notification(remaining)
            except socket.timeout:
                raise AssertionError("timed out waiting for a notification; got %s"
                                     % summarize(got))
            got.append(msg)
            if pred(msg):
                return got

    def sync(self, timeout=None):
        """A daemon.status round trip; returns the notifications that arrived before its
        response (and empties the queue)."""
        id = self.send_request("daemon.status")
        self.wait_response(id, timeout)
        out = list(self.notifications)
        self.notifications.clear()
        return out

    def read_until_closed(self, timeout=T_RPC):
        """Reads everything until the daemon closes the connection; returns the raw bytes.
        AssertionError if it stays open."""
        deadline = time.monotonic() + timeout
        data = bytes(self.buf)
        self.buf.clear()
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError("the connection was not closed within %.0f s (%d bytes read)"
                                     % (timeout, len(data)))
            self.sock.settimeout(remaining)
            try:
                chunk = self.sock.recv(1 << 20)
            except ConnectionResetError:
                chunk = b""
            except socket.timeout:
                continue
            if not chunk:
                self.closed = True
                return data
            data += chunk

    def close(self):
        try:
            self.sock.close()
        except OSError:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def summarize(msgs, limit=30):
    out = []
    for m in msgs[-limit:]:
        if isinstance(m, dict) and "method" in m:
            p = m.get("params") or {}
            keys = ("scene_id", "state", "frames", "total", "reason")
            out.append("%s(%s)" % (m["method"], ", ".join("%s=%r" % (k, p[k]) for k in keys if k in p)))
        else:
            out.append(repr(m)[:200])
    return "[" + "; ".join(out) + "]"


# --------------------------------------------------------------------------- rsdctl

class CtlResult:
    def __init__(self, cmd, proc):
        self.cmd = cmd
        self.rc = proc.returncode
        self.stdout = proc.stdout
        self.stderr = proc.stderr
        self.json = None
        try:
            if self.stdout.strip():
                self.json = json.loads(self.stdout)
        except ValueError:
            self.json = None

    def __repr__(self):
        return ("rsdctl %s -> exit %r\n--- stdout:\n%s\n--- stderr:\n%s"
                % (" ".join(self.cmd[1:]), self.rc, self.stdout[-3000:], self.stderr[-3000:]))


def rsdctl(args, socket_path=None, json_out=False, timeout=T_RECORD):
    cmd = [RSDCTL]
    if socket_path is not None:
        cmd += ["--socket", socket_path]
    if json_out:
        cmd.append("--json")
    cmd += [str(a) for a in args]
    env = dict(os.environ)
    env.pop("NOTIFY_SOCKET", None)
    try:
        p = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, text=True,
                           timeout=timeout, env=env, preexec_fn=_child_setup)
    except subprocess.TimeoutExpired as e:
        raise AssertionError("rsdctl %s did not finish within %.0f s (stdout %r, stderr %r)"
                             % (" ".join(cmd[1:]), timeout, e.stdout, e.stderr))
    return CtlResult(cmd, p)


# --------------------------------------------------------------------------- PNG

PNG_SIG = b"\x89PNG\r\n\x1a\n"


def png_header(data):
    """(width, height, bit_depth, color_type) from the IHDR chunk."""
    if data[:8] != PNG_SIG:
        raise AssertionError("not a PNG (starts with %r)" % data[:8])
    length, ctype = struct.unpack(">I4s", data[8:16])
    if ctype != b"IHDR" or length != 13:
        raise AssertionError("PNG without IHDR first")
    w, h, bd, ct = struct.unpack(">IIBB", data[16:26])
    return w, h, bd, ct


def decode_depth_png(data):
    """A 16-bit greyscale PNG → uint16 array (H, W)."""
    w, h, bd, ct = png_header(data)
    if (bd, ct) != (16, 0):
        raise AssertionError("depth PNG is bit depth %d colour type %d, expected 16-bit grey (16, 0)"
                             % (bd, ct))
    im = Image.open(io.BytesIO(data))
    im.load()
    # Pillow opens 16-bit grey as "I;16" (newer) or "I" (older, int32 values).
    if im.mode not in ("I;16", "I;16B", "I;16L", "I"):
        raise AssertionError("depth PNG opened as mode %r" % im.mode)
    a = np.array(im)
    if a.dtype != np.uint16:
        if a.size and (int(a.min()) < 0 or int(a.max()) > 65535):
            raise AssertionError("depth values outside uint16")
        a = a.astype(np.uint16)
    if a.shape != (h, w):
        raise AssertionError("depth array shape %r, IHDR says %r" % (a.shape, (h, w)))
    return a


def decode_color_png(data):
    """An 8-bit RGB PNG → uint8 array (H, W, 3)."""
    w, h, bd, ct = png_header(data)
    if (bd, ct) != (8, 2):
        raise AssertionError("colour PNG is bit depth %d colour type %d, expected RGB8 (8, 2)"
                             % (bd, ct))
    im = Image.open(io.BytesIO(data))
    im.load()
    if im.mode != "RGB":
        raise AssertionError("colour PNG opened as mode %r" % im.mode)
    a = np.array(im)
    if a.dtype != np.uint8 or a.shape != (h, w, 3):
        raise AssertionError("colour array %r %r" % (a.dtype, a.shape))
    return a


def attachment_array(meta, data):
    """A raw attachment → numpy array per its dtype/shape."""
    dt = np.dtype(meta["dtype"])
    shape = tuple(meta["shape"])
    if len(data) != meta["nbytes"] or int(np.prod(shape)) * dt.itemsize != len(data):
        raise AssertionError("attachment %r: %d bytes do not match dtype/shape" % (meta, len(data)))
    return np.frombuffer(data, dtype=dt).reshape(shape)


# --------------------------------------------------------------------------- database

def db_connect(path, readonly=True):
    if readonly:
        con = sqlite3.connect("file:%s?mode=ro" % path, uri=True, timeout=15)
    else:
        con = sqlite3.connect(path, timeout=15)
    con.row_factory = sqlite3.Row
    return con


def db_query(path, sql, args=(), readonly=True):
    con = db_connect(path, readonly)
    try:
        return [dict(r) for r in con.execute(sql, args).fetchall()]
    finally:
        con.close()


def db_scene(path, scene_id):
    rows = db_query(path, "SELECT * FROM scenes WHERE id = ?", (scene_id,))
    return rows[0] if rows else None


def db_frames(path, scene_id, columns="idx, sequence, timestamp_ms, flags"):
    return db_query(path, "SELECT %s FROM frames WHERE scene_id = ? ORDER BY idx" % columns,
                    (scene_id,))


def db_frame_count(path, scene_id):
    return db_query(path, "SELECT count(*) AS n FROM frames WHERE scene_id = ?", (scene_id,))[0]["n"]


def db_frame_blobs(path, scene_id, idx):
    rows = db_query(path, "SELECT depth_png, color_png FROM frames WHERE scene_id = ? AND idx = ?",
                    (scene_id, idx))
    if not rows:
        raise AssertionError("no frame %d of scene %d in the database" % (idx, scene_id))
    return bytes(rows[0]["depth_png"]), bytes(rows[0]["color_png"])


def db_integrity(path):
    """PRAGMA integrity_check through a read-write connection (recovers a hot WAL the way
    the daemon would)."""
    con = sqlite3.connect(path, timeout=15)
    try:
        return [r[0] for r in con.execute("PRAGMA integrity_check").fetchall()]
    finally:
        con.close()


# --------------------------------------------------------------------------- test case

class RsdTestCase(unittest.TestCase):
    """Starts daemons with start_daemon(); they are stopped and removed afterwards, and
    their logs are printed when the test failed."""

    maxDiff = 4000

    def setUp(self):
        self._daemons = []

    def start_daemon(self, **kw):
        wait_ready = kw.pop("wait_ready", True)
        d = Daemon(**kw)
        self._daemons.append(d)
        self.addCleanup(self._cleanup_daemon, d)
        d.start(wait_ready=wait_ready)
        return d

    def client(self, daemon, **kw):
        c = daemon.client(**kw)
        self.addCleanup(c.close)
        return c

    def _failed(self):
        outcome = getattr(self, "_outcome", None)
        if outcome is None:
            return True
        if getattr(outcome, "success", True) is False:
            return True
        result = getattr(outcome, "result", None)
        if result is not None:
            for lst in (result.failures, result.errors):
                if any(t is self for t, _ in lst):
                    return True
        errors = getattr(outcome, "errors", None)   # Python < 3.11
        if errors:
            return any(exc is not None for _, exc in errors)
        return False

    def _cleanup_daemon(self, d):
        d.close()
        if self._failed() or VERBOSE:
            sys.stderr.write("\n----- rsdd log (%s) %s -----\n%s\n----- notify: %r\n"
                             % (self.id(), d.dir, d.log(), d.notify_lines()))
        d.remove()

    # -- assertions
    def assertRpcError(self, resp, code, id="any", param=None, msg=None):
        """resp is an error response with that code, the matching data.name, a message,
        and (for -32602) a message naming `param`."""
        ctx = "%s\nresponse: %s" % (msg or "", json.dumps(resp)[:2000])
        self.assertIsInstance(resp, dict, ctx)
        self.assertEqual(resp.get("jsonrpc"), "2.0", ctx)
        self.assertNotIn("result", resp, ctx)
        self.assertIn("error", resp, ctx)
        err = resp["error"]
        self.assertIsInstance(err, dict, ctx)
        self.assertEqual(err.get("code"), code, ctx)
        self.assertIsInstance(err.get("message"), str, ctx)
        self.assertTrue(err["message"], ctx)
        self.assertIsInstance(err.get("data"), dict, ctx)
        self.assertEqual(err["data"].get("name"), ERROR_NAMES[code], ctx)
        if id != "any":
            self.assertIn("id", resp, ctx)
            self.assertEqual(resp["id"], id, ctx)
        if param is not None:
            self.assertIn(param, err["message"], "the message should name %r. %s" % (param, ctx))

    def assertCallFails(self, client, method, params, code, param=None):
        id = client.send_request(method, params)
        resp = client.wait_response(id)
        self.assertRpcError(resp, code, id=id, param=param,
                            msg="request: %s %s" % (method, json.dumps(params)))
        return resp

    def assertCtl(self, res, rc=0):
        self.assertEqual(res.rc, rc, repr(res))
        return res

    def record(self, daemon, frames=20, label="", timeout=T_RECORD, expect="complete", **params):
        """scene.record on a fresh subscribed connection; waits for the scene to leave
        'recording'; returns (scene_id, final scene.state params, record result, notifications)."""
        with daemon.client() as c:
            c.call("events.subscribe", {"topics": ["scene"]})
            p = {"frames": frames, "label": label}
            p.update(params)
            res = c.call("scene.record", p)
            sid = res["scene_id"]
            got = c.collect_until(lambda m: m.get("method") == "scene.state"
                                  and m["params"].get("scene_id") == sid
                                  and m["params"].get("state") != "recording", timeout)
        final = got[-1]["params"]
        if expect is not None:
            self.assertEqual(final["state"], expect, "scene %d ended %r; notifications %s"
                             % (sid, final, summarize(got)))
        return sid, final, res, got
