"""rsd: the Python client for rsdd (JSON-RPC 2.0 over a Unix socket; proto/PROTOCOL.md).

    import rsd
    with rsd.Client("/run/rsd/rsd.sock") as c:
        print(c.daemon_status())
        result, arrays = c.call_arrays("scene.gt", id=7)   # numpy arrays by attachment name

    # online augmentation: batches of noisy depth made by the daemon from processed scenes
    for b in rsd.augment_batches("/run/rsd/rsd.sock", "rig", label="lab", batch=16):
        step(b["depth"], b["clean"], b["color"], b["valid"])

Methods are attributes with dots as underscores (c.scene_list(label="desk")); errors raise
RpcError with the daemon's code, name and message. Notifications go to on_event(method,
params) when given. Standard library plus numpy (numpy only for call_arrays and
augment_batches); the PyTorch dataset is in rsd.torch, which alone imports torch.

A Client is one connection and is not thread-safe: use one per thread (or per DataLoader
worker; see rsd.torch).
"""
import array
import json
import mmap
import os
import socket
import time

__all__ = ["Client", "RpcError", "ProtocolError", "default_socket_path", "attachment_arrays",
           "augment_batches"]


class RpcError(Exception):
    """An error response: .method (the request's), .code (proto/errors.h), .name (the
    stable short name, e.g. "not_found"), .message (a sentence for people)."""

    def __init__(self, method, error):
        self.method = method
        self.code = error.get("code")
        self.name = (error.get("data") or {}).get("name")
        self.message = error.get("message", "")
        super().__init__("%s: %s (%s %s)" % (method, self.message, self.code, self.name))


class ProtocolError(ConnectionError):
    """rsdd sent something the framing does not allow (a line that is not a JSON object,
    attachment sizes that do not match their dtype and shape). The connection is closed,
    since it cannot be resynchronised."""


_numpy = None


def _np():
    """numpy, or None without it (imported on first use: `import rsd` does not need it)."""
    global _numpy
    if _numpy is None:
        try:
            import numpy
            _numpy = numpy
        except ImportError:
            _numpy = False
    return _numpy or None


def default_socket_path():
    """$RSD_SOCKET, else the system service's /run/rsd/rsd.sock when it exists, else the
    user daemon's $XDG_RUNTIME_DIR/rsd.sock."""
    if os.environ.get("RSD_SOCKET"):
        return os.environ["RSD_SOCKET"]
    if os.path.exists("/run/rsd/rsd.sock"):
        return "/run/rsd/rsd.sock"
    return os.path.join(os.environ.get("XDG_RUNTIME_DIR", "/run"), "rsd.sock")


def attachment_arrays(attachments):
    """[(meta, data)] as returned by Client.request -> {name: array}.

    Raw attachments become numpy arrays of their dtype and shape that share the received
    buffer (no copy; writable, so torch.from_numpy takes them without a warning). Encoded
    ones ("encoding": "png") stay bytes-like. ProtocolError when nbytes does not match the
    dtype and shape."""
    np = _np()
    if np is None:
        raise ImportError("rsd.attachment_arrays needs numpy (apt-get install python3-numpy)")
    arrays = {}
    for meta, data in attachments:
        if meta.get("encoding"):
            arrays[meta["name"]] = data
            continue
        dt = np.dtype(meta["dtype"])
        shape = tuple(meta["shape"])
        n = dt.itemsize
        for s in shape:
            n *= s
        if n != len(data):
            raise ProtocolError("attachment %r: %d bytes for dtype %s shape %r (%d expected)"
                                % (meta.get("name"), len(data), meta["dtype"], list(shape), n))
        arrays[meta["name"]] = np.frombuffer(data, dtype=dt).reshape(shape)
    return arrays


class Client:
    """One connection to rsdd.

    Client(socket_path=None, timeout=60.0, on_event=None)
        socket_path  default: default_socket_path()
        timeout      seconds any single read or write may block (socket.timeout after it)
        on_event     called as on_event(method, params) for every notification read

    call(method, **params) returns the result; call_arrays(method, **params) returns
    (result, {name: numpy array}); request(method, params, timeout) returns (result,
    [(meta, data)]), data a bytes-like object (a memoryview of the received buffer, or a
    bytearray; bytes(data) for a copy). send_request/wait_response split a request in two,
    so that one can be outstanding while others are made: answers are matched by id, and
    one that arrives while another is awaited is kept for its own wait_response (an
    augment.next that waits for its batch is overtaken by later answers). Errors raise
    RpcError; a connection that breaks, or breaks the framing, raises ConnectionError
    (ProtocolError) and is closed.
    """

    def __init__(self, socket_path=None, timeout=60.0, on_event=None):
        self.path = os.fspath(socket_path) if socket_path is not None else default_socket_path()
        self.timeout = timeout
        self.on_event = on_event
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.settimeout(timeout)
        try:
            self._sock.connect(self.path)
        except BaseException:
            self._sock.close()
            raise
        self._buf = bytearray()
        self._fds = []       # descriptors that came with answers (SCM_RIGHTS), not yet taken
        self._next_id = 0
        self._pending = {}   # id -> [method, response or None] of requests sent, not yet returned

    # -- plumbing
    @property
    def closed(self):
        return self._sock is None

    def close(self):
        if self._sock:
            self._sock.close()
            self._sock = None
        for fd in self._fds:
            os.close(fd)
        self._fds = []
        self._pending.clear()
        self._buf = bytearray()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _socket(self):
        if self._sock is None:
            raise ConnectionError("the connection to rsdd is closed")
        return self._sock

    def _fill(self):
        # recvmsg, not recv: an answer may carry a descriptor (augment.open's shared memory),
        # which comes with the read of its first byte
        data, anc, _, _ = self._socket().recvmsg(1 << 20, socket.CMSG_SPACE(4 * array.array("i").itemsize))
        for level, kind, payload in anc:
            if level == socket.SOL_SOCKET and kind == socket.SCM_RIGHTS:
                fds = array.array("i")
                fds.frombytes(payload[:len(payload) - len(payload) % fds.itemsize])
                self._fds.extend(fds)
        if not data:
            raise ConnectionError("rsdd closed the connection")
        self._buf += data

    def take_fd(self):
        """The oldest descriptor that came with an answer (the caller owns it)."""
        if not self._fds:
            raise ProtocolError("rsdd's answer came without the descriptor it should carry")
        return self._fds.pop(0)

    def _read_line(self):
        while True:
            i = self._buf.find(b"\n")
            if i >= 0:
                line = bytes(self._buf[:i])
                del self._buf[:i + 1]      # O(1): bytearray deletes its head in place
                return line
            self._fill()

    def _read_into(self, view):
        """Fills the writable buffer view: the bytes already buffered, then recv_into
        straight into it, so bulk data is copied once (socket to its final buffer)."""
        n = len(view)
        k = min(n, len(self._buf))
        if k:
            with memoryview(self._buf) as mv:
                view[:k] = mv[:k]
            del self._buf[:k]
        sock = self._socket()
        while k < n:
            got = sock.recv_into(view[k:])
            if not got:
                raise ConnectionError("rsdd closed the connection inside an attachment")
            k += got

    def _read_exact(self, n, raw=False):
        """n bytes as a new bytes-like buffer. A raw array's buffer comes from numpy when it
        is there: np.empty is not zero-filled first, and numpy asks for huge pages for large
        arrays, so the one copy is several times faster than into a bytearray(n)."""
        if raw and _np() is not None:
            data = memoryview(_np().empty(n, dtype=_np().uint8))
            self._read_into(data)
            return data
        data = bytearray(n)
        with memoryview(data) as v:
            self._read_into(v)
        return data

    def _read_message(self):
        while True:
            line = self._read_line()
            if line.strip():
                break
        try:
            msg = json.loads(line)
        except ValueError:
            msg = None
        if not isinstance(msg, dict):
            self.close()
            raise ProtocolError("rsdd sent a line that is not a JSON object: %r" % line[:200])
        result = msg.get("result")
        if isinstance(result, dict) and "attachments" in result:
            atts = []
            try:
                for a in result["attachments"]:
                    n = a.get("nbytes") if isinstance(a, dict) else None
                    if not isinstance(n, int) or isinstance(n, bool) or n < 0:
                        raise ProtocolError("attachment without a valid nbytes: %r" % (a,))
                    atts.append((a, self._read_exact(n, raw=not a.get("encoding"))))
            except BaseException:
                self.close()   # stopped inside a message: the byte stream cannot be resynchronised
                raise
            msg["_attachments"] = atts
        return msg

    def _dispatch(self, msg, waiting=None):
        """Files a message that is not the awaited response. Returns True if it is."""
        if "id" not in msg:
            if self.on_event:
                self.on_event(msg.get("method"), msg.get("params"))
            return False
        mid = msg["id"]
        if waiting is not None and mid == waiting:
            return True
        if mid in self._pending:
            self._pending[mid][1] = msg        # another request's answer, kept for it
        elif mid is None and "error" in msg and waiting is not None:
            # a connection-level error (-32006 too large, -32010 too many clients); rsdd
            # closes the connection after it
            raise RpcError(self._pending.get(waiting, ["?"])[0], msg["error"])
        return False                           # else an answer nobody waits for: dropped

    # -- requests
    def send_request(self, method, params=None, arrays=None):
        """Sends a request without waiting for it; returns its id for wait_response().
        arrays: {name: numpy array} sent as the request's attachments (raw, C order)."""
        self._next_id += 1
        rid = self._next_id
        params = dict(params or {})
        bufs = []
        if arrays:
            np = _np()
            atts = []
            for name, a in arrays.items():
                a = np.ascontiguousarray(a)
                atts.append({"name": name, "dtype": a.dtype.str, "shape": list(a.shape), "nbytes": a.nbytes})
                bufs.append(memoryview(a).cast("B"))
            params["attachments"] = atts
        line = json.dumps({"jsonrpc": "2.0", "id": rid, "method": method, "params": params},
                          separators=(",", ":"))
        sock = self._socket()
        sock.settimeout(self.timeout)
        sock.sendall(line.encode() + b"\n")
        for b in bufs:
            sock.sendall(b)
        self._pending[rid] = [method, None]
        return rid

    def wait_response(self, rid, timeout=None):
        """Waits for the response to request rid; returns (result, [(meta, data)]) (data
        bytes-like, see request) or raises RpcError. Notifications read meanwhile go to
        on_event. timeout: seconds a single read may block (default: the Client's)."""
        if rid not in self._pending:
            raise ValueError("no request %r is outstanding on this connection" % (rid,))
        method, msg = self._pending[rid]
        try:
            while msg is None:
                self._socket().settimeout(timeout or self.timeout)
                m = self._read_message()
                if self._dispatch(m, rid):
                    msg = m
        finally:
            if msg is not None or self._sock is None:
                self._pending.pop(rid, None)
        if "error" in msg:
            raise RpcError(method, msg["error"])
        return msg.get("result"), msg.get("_attachments", [])

    def forget(self, rid):
        """Gives up on request rid: its response is dropped when it comes."""
        self._pending.pop(rid, None)

    def request(self, method, params=None, timeout=None):
        """Sends a request and returns (result, attachments as [(meta, data)]): data is
        bytes-like, the received buffer itself (a memoryview for raw arrays, a bytearray for
        encoded ones such as PNG)."""
        return self.wait_response(self.send_request(method, params), timeout)

    def call(self, method, **params):
        return self.request(method, params)[0]

    def call_arrays(self, method, **params):
        """The result and its attachments by name: raw ones as numpy arrays of their dtype
        and shape, read straight into their own buffers (one copy, from the socket; the
        arrays are writable), encoded ones (PNG) as bytes-like objects."""
        result, atts = self.request(method, params)
        return result, attachment_arrays(atts)

    def wait_event(self, predicate, timeout=None):
        """Reads notifications until predicate(method, params) is true; returns (method, params)."""
        deadline = time.monotonic() + (timeout or 3600)
        while True:
            self._socket().settimeout(max(0.1, deadline - time.monotonic()))
            msg = self._read_message()
            if "id" in msg:
                self._dispatch(msg)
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


# --------------------------------------------------------------------------- augmentation

AUGMENT_ARRAYS = ("depth", "clean", "color", "valid")


def augment_batches(client_or_path, generator, scenes=None, label=None, batch=8, width=None,
                    height=None, seed=1, rank=0, world=1, lookahead=4, gt=None, max_batches=None,
                    transport="socket", images=None, camera=None):
    """Batches of online augmentation: noisy depth that rsdd generates from the clean depth
    of processed scenes (augment.open, augment.next, augment.close in proto/PROTOCOL.md).

    A generator. Iterating it opens the stream (on the first next(), not when it is made),
    then yields one dict per batch, forever or until max_batches:

        depth    float32 [batch, height, width]     metres; 0 where the generator dropped the return
        clean    float32 [batch, height, width]     the depth the noise was added to; 0 = hole
        color    uint8   [batch, height, width, 3]  RGB, the scene's colour median
        valid    uint8   [batch, height, width]     1 where depth is valid (depth > 0)
        index    int                                 the batch number, from 0
        generate_s float                             the daemon's time to generate it, s
        samples  [{"index": g, "scene": id}]         per sample: its global index and scene
        stream   int                                 the daemon's stream id

    With transport="socket" (the default) the arrays are the received buffers themselves
    (read once from the socket, writable, not reused): keep them as long as you like. With
    transport="shm" the daemon writes the batches into shared memory this process maps (a
    sealed memfd passed once over the socket) and no array crosses the socket: the arrays are
    views of a slot, valid until you ask for the next batch (the request releases the slot
    to the daemon), so copy what you keep longer. The stream is closed when the generator ends,
    fails, or is closed or collected early (break, gen.close(), GeneratorExit): on a
    connection of its own by closing the connection, on a shared Client by augment.close.

    Parameters (as augment.open; None leaves the daemon's default):
        client_or_path  a socket path (str or path-like; None: default_socket_path()), for a
                        connection the generator opens and owns, or an rsd.Client to share.
                        A shared Client must not be used from another thread meanwhile.
        generator       a model name ("rig", "rig@3"; physical or VAE) or "naive" (the
                        random_dropout and gaussian_noise baselines at D435 defaults)
        scenes, label   scene ids, or a label; default: every processed scene
        batch           samples per batch, 1..64 (the transfer unit)
        width, height   output size, both or neither (default: the scenes' own, which must
                        then agree); nearest for depth and masks, bilinear for colour
        seed            the stream is a function of seed (and scenes, generator, size)
        rank, world     this consumer gets the samples g with g mod world == rank: several
                        consumers with the same seed get disjoint parts of one stream
        lookahead       batches the daemon generates ahead of this consumer, 1..16
        gt              "proxy" (default: the consolidation's proxy ground truth) or
                        "truth" (the simulator's clean depth, simulated scenes only)
        max_batches     stop after that many batches (default: never)
        transport       "socket" or "shm" (see above)
        images          instead of scenes: your own clean RGB-D, (depth, color) with depth
                        float32 [n, h, w] in metres (0 = hole) and color uint8 [n, h, w, 3]
                        or None; sent once with augment.open. Samples then carry "image"
                        (the index) instead of "scene".
        camera          with images: their camera, {"camera": "D435"|"D415", "fx", "fy",
                        "cx", "cy", "baseline_m", "depth_scale"}, each optional (default the
                        model's nominal calibration at that size)

    Sample g of batch b is g = (b * batch + j) * world + rank (j = 0 .. batch-1). One
    augment.next is kept outstanding while the consumer works on a batch, so the transfer
    of the next batch overlaps the consumer's work.

    Raises RpcError: -32001 no such model or scene, -32005 too many streams (8 per daemon)
    or a scene that is not processed, -32602 bad params, -32603 the generation failed (the
    daemon closed the stream); ConnectionError when the daemon goes away.
    """
    params = {"generator": generator, "batch": batch, "seed": seed, "rank": rank, "world": world,
              "lookahead": lookahead}
    if transport not in ("socket", "shm"):
        raise ValueError("transport must be socket or shm")
    if transport == "shm":
        params["transport"] = "shm"
    arrays = None
    if images is not None:
        if scenes is not None or label is not None:
            raise ValueError("give images or scenes/label, not both")
        np = _np()
        depth, color = images
        depth = np.asarray(depth, dtype="<f4")
        arrays = {"depth": depth}
        if color is not None:
            arrays["color"] = np.asarray(color, dtype=np.uint8)
        params["image"] = dict(camera or {})
    params["_arrays"] = arrays
    if scenes is not None:
        params["scenes"] = [int(s) for s in scenes]
    for k, v in (("label", label), ("width", width), ("height", height), ("gt", gt)):
        if v is not None:
            params[k] = v
    if max_batches is not None and max_batches < 0:
        raise ValueError("max_batches must be >= 0")
    return _augment_batches(client_or_path, params, max_batches)


def _slot_arrays(shm, opened, result):
    """The batch's arrays as views of its shared-memory slot."""
    np = _np()
    base = result["slot"] * opened["shm"]["slot_bytes"]
    n = len(result["samples"])      # a finite stream's last batch can be short
    out = {}
    for a in opened["arrays"]:
        shape = [n] + list(a["shape"][1:])
        count = 1
        for d in shape:
            count *= d
        out[a["name"]] = np.frombuffer(shm, dtype=a["dtype"], count=count,
                                       offset=base + a["offset"]).reshape(shape)
    return out


def _augment_batches(client_or_path, params, max_batches):
    own = not isinstance(client_or_path, Client)
    c = Client(client_or_path) if own else client_or_path
    stream = None
    rid = None
    try:
        arrays = params.pop("_arrays", None)
        opened = c.wait_response(c.send_request("augment.open", params, arrays=arrays))[0]
        stream = opened["stream"]
        shm = None
        if "shm" in opened:
            fd = c.take_fd()
            try:
                shm = mmap.mmap(fd, opened["shm"]["bytes"])
            finally:
                os.close(fd)
        delivered = 0
        held = None    # the slot of the batch last yielded: released by the request after it

        def more():
            return max_batches is None or delivered < max_batches

        def next_params():
            p = {"stream": stream}
            if held is not None:
                p["release"] = [held]
            return p

        if more():
            rid = c.send_request("augment.next", next_params())
        while rid is not None:
            result, atts = c.wait_response(rid)
            rid = None
            delivered += 1
            if more():
                rid = c.send_request("augment.next", next_params())
                held = None
            if shm is not None:
                held = result["slot"]
                arrays = _slot_arrays(shm, opened, result)
            else:
                arrays = attachment_arrays(atts)
            missing = [n for n in AUGMENT_ARRAYS if n not in arrays]
            if missing:
                raise ProtocolError("augment.next of stream %r came without %s (got %s)"
                                    % (stream, ", ".join(missing), ", ".join(arrays) or "nothing"))
            out = {n: arrays[n] for n in AUGMENT_ARRAYS}
            out.update(index=result["index"], samples=result["samples"], stream=stream,
                       generate_s=result.get("generate_s"))
            yield out
    finally:
        if own:
            c.close()                     # the daemon closes the connection's streams with it
        elif not c.closed:
            if rid is not None:
                c.forget(rid)             # answered before augment.close; dropped
            if stream is not None:
                try:
                    c.call("augment.close", stream=stream)
                except (RpcError, OSError):
                    pass                  # already gone (a failed generation closes it)
