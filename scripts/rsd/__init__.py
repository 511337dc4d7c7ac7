"""rsd: the Python client for rsdd (JSON-RPC 2.0 over a Unix socket; proto/PROTOCOL.md).

    import rsd
    with rsd.Client("/run/rsd/rsd.sock") as c:
        print(c.daemon_status())
        result, arrays = c.call_arrays("scene.gt", id=7)   # numpy arrays by attachment name

Methods are attributes with dots as underscores (c.scene_list(label="desk")); errors raise
RpcError with the daemon's code, name and message. Notifications go to on_event(method,
params) when given. Standard library plus numpy (numpy only for call_arrays).
"""
import json
import os
import socket
import time

__all__ = ["Client", "RpcError", "default_socket_path"]


class RpcError(Exception):
    def __init__(self, method, error):
        self.method = method
        self.code = error.get("code")
        self.name = (error.get("data") or {}).get("name")
        self.message = error.get("message", "")
        super().__init__("%s: %s (%s %s)" % (method, self.message, self.code, self.name))


def default_socket_path():
    if os.environ.get("RSD_SOCKET"):
        return os.environ["RSD_SOCKET"]
    if os.path.exists("/run/rsd/rsd.sock"):
        return "/run/rsd/rsd.sock"
    return os.path.join(os.environ.get("XDG_RUNTIME_DIR", "/run"), "rsd.sock")


class Client:
    def __init__(self, socket_path=None, timeout=60.0, on_event=None):
        self.path = socket_path or default_socket_path()
        self.timeout = timeout
        self.on_event = on_event
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.settimeout(timeout)
        self._sock.connect(self.path)
        self._buf = bytearray()
        self._next_id = 0

    # -- plumbing
    def close(self):
        if self._sock:
            self._sock.close()
            self._sock = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _fill(self):
        data = self._sock.recv(1 << 20)
        if not data:
            raise ConnectionError("rsdd closed the connection")
        self._buf += data

    def _read_line(self):
        while True:
            i = self._buf.find(b"\n")
            if i >= 0:
                line = bytes(self._buf[:i])
                del self._buf[:i + 1]
                return line
            self._fill()

    def _read_exact(self, n):
        while len(self._buf) < n:
            self._fill()
        data = bytes(self._buf[:n])
        del self._buf[:n]
        return data

    def _read_message(self):
        while True:
            line = self._read_line()
            if line.strip():
                break
        msg = json.loads(line)
        result = msg.get("result")
        if isinstance(result, dict) and "attachments" in result:
            msg["_attachments"] = [(a, self._read_exact(a["nbytes"])) for a in result["attachments"]]
        return msg

    def request(self, method, params=None, timeout=None):
        """Sends a request and returns (result, attachments as [(meta, bytes)])."""
        self._next_id += 1
        rid = self._next_id
        line = json.dumps({"jsonrpc": "2.0", "id": rid, "method": method, "params": params or {}})
        self._sock.settimeout(timeout or self.timeout)
        self._sock.sendall(line.encode() + b"\n")
        while True:
            msg = self._read_message()
            if "id" not in msg:
                if self.on_event:
                    self.on_event(msg.get("method"), msg.get("params"))
                continue
            if msg["id"] != rid:
                continue
            if "error" in msg:
                raise RpcError(method, msg["error"])
            return msg["result"], msg.get("_attachments", [])

    def call(self, method, **params):
        return self.request(method, params)[0]

    def call_arrays(self, method, **params):
        """The result and its raw attachments as numpy arrays, by name."""
        import numpy as np
        result, atts = self.request(method, params)
        arrays = {}
        for meta, data in atts:
            if meta.get("encoding"):
                arrays[meta["name"]] = data
            else:
                arrays[meta["name"]] = np.frombuffer(data, dtype=np.dtype(meta["dtype"])).reshape(meta["shape"])
        return result, arrays

    def wait_event(self, predicate, timeout=None):
        """Reads notifications until predicate(method, params) is true; returns (method, params)."""
        deadline = time.monotonic() + (timeout or 3600)
        while True:
            self._sock.settimeout(max(0.1, deadline - time.monotonic()))
            msg = self._read_message()
            if "id" in msg:
                continue
            if self.on_event:
                self.on_event(msg.get("method"), msg.get("params"))
            if predicate(msg.get("method"), msg.get("params")):
                return msg.get("method"), msg.get("params")

    def wait_job(self, job_id, timeout=None):
        """Waits for a job to end (needs events.subscribe with "job"); returns its job.state params."""
        _, p = self.wait_event(lambda m, p: m == "job.state" and p["job_id"] == job_id
                               and p["state"] in ("done", "failed", "cancelled"), timeout)
        return p

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        method = name.replace("_", ".", 1)
        return lambda **params: self.call(method, **params)
