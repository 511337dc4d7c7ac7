#!/usr/bin/python3
"""Malformed and hostile input on a raw socket. Throughout, a second client keeps being
served (daemon.status after each step) and the daemon stays alive."""
import sys

sys.dont_write_bytecode = True
import json
import socket
import time
import unittest

import rsdtest
from rsdtest import (PARSE_ERROR, INVALID_REQUEST, METHOD_NOT_FOUND, INVALID_PARAMS, NOT_FOUND,
                     TOO_LARGE, RsdTestCase, RpcClient, ConnectionClosed)


class BadRequests(RsdTestCase):
    def setUp(self):
        super().setUp()
        self.d = self.start_daemon()
        self.other = self.client(self.d)   # the bystander that must keep being served
        self.c = self.client(self.d)

    def still_served(self, what):
        self.assertTrue(self.d.alive(), "rsdd died after %s" % what)
        st = self.other.call("daemon.status")
        self.assertEqual(st["pid"], self.d.pid, "after %s" % what)

    def raw(self, c, data):
        """Sends raw bytes, returns the next message."""
        c.send_raw(data)
        return c.read_message()

    def test_parse_error(self):
        for line in (b'{"jsonrpc":"2.0","id":1,"method":"daemon.status"\n',
                     b'{"jsonrpc":"2.0", bad\n',
                     b'not json at all\n',
                     b'{"jsonrpc":"2.0","id":1,"method":"daemon.status"}}\n',
                     b'\xff\xfe{}\n'):
            resp = self.raw(self.c, line)
            self.assertRpcError(resp, PARSE_ERROR, id=None, msg="line %r" % line)
            self.still_served("parse error %r" % line)
        # the connection is still usable after parse errors
        self.assertEqual(self.c.call("daemon.status")["pid"], self.d.pid)

    def test_invalid_request(self):
        cases = [
            (b'42\n', None),
            (b'"daemon.status"\n', None),
            (b'null\n', None),
            (b'{}\n', None),
            (b'{"foo":1}\n', None),
            (b'{"jsonrpc":"2.0","id":1}\n', (1, None)),
            (b'{"id":2,"method":"daemon.status"}\n', (2, None)),
            (b'{"jsonrpc":"1.0","id":3,"method":"daemon.status"}\n', (3, None)),
            (b'{"jsonrpc":2,"id":4,"method":"daemon.status"}\n', (4, None)),
            (b'{"jsonrpc":"2.0","id":5,"method":5}\n', (5, None)),
            (b'{"jsonrpc":"2.0","id":6,"method":null}\n', (6, None)),
            (b'{"jsonrpc":"2.0","id":{"a":1},"method":"daemon.status"}\n', None),
            (b'{"jsonrpc":"2.0","id":[1],"method":"daemon.status"}\n', None),
            (b'{"jsonrpc":"2.0","id":true,"method":"daemon.status"}\n', None),
        ]
        for line, ids in cases:
            resp = self.raw(self.c, line)
            self.assertRpcError(resp, INVALID_REQUEST, msg="line %r" % line)
            if ids is None:
                self.assertIsNone(resp.get("id"), "line %r: id must be null: %r" % (line, resp))
            else:
                self.assertIn(resp.get("id"), ids, "line %r" % line)
            self.still_served("invalid request %r" % line)

    def test_batch_rejected(self):
        for line in (b'[{"jsonrpc":"2.0","id":1,"method":"daemon.status"},'
                     b'{"jsonrpc":"2.0","id":2,"method":"daemon.status"}]\n',
                     b'[]\n'):
            resp = self.raw(self.c, line)
            self.assertIsInstance(resp, dict, "a batch must get one error object, got %r" % resp)
            self.assertRpcError(resp, INVALID_REQUEST, id=None, msg="line %r" % line)
            self.still_served("batch")
        # neither member of the batch was executed: the next message answers this request
        self.assertEqual(self.c.call("daemon.status")["pid"], self.d.pid)

    def test_method_not_found(self):
        # an empty method name: a string, yet no method; the contract allows either code
        resp = self.c.request("", {}, id=76)
        self.assertIn(resp.get("error", {}).get("code"), (METHOD_NOT_FOUND, INVALID_REQUEST), resp)
        self.assertEqual(resp.get("id"), 76, resp)
        for method in ("no.such.method", "daemon.Status", "scene.record ", "scene"):
            resp = self.c.request(method, {}, id=77)
            self.assertRpcError(resp, METHOD_NOT_FOUND, id=77, msg="method %r" % method)
            self.still_served("unknown method")
        resp = self.c.request("no.such.method", id="a-string-id")
        self.assertRpcError(resp, METHOD_NOT_FOUND, id="a-string-id")

    def test_invalid_params(self):
        c = self.c
        cases = [
            ("scene.get", {"id": "x"}, "id"),
            ("scene.get", {"id": 1.5}, "id"),
            ("scene.get", {}, "id"),
            ("scene.get", None, "id"),
            ("scene.delete", {"id": None}, "id"),
            ("scene.cancel", {"id": [1]}, "id"),
            ("scene.frame", {"id": 1}, "index"),
            ("scene.export", {"id": "1"}, "id"),
            ("scene.record", {"frames": -1}, "frames"),
            ("scene.record", {"frames": 0}, "frames"),
            ("scene.record", {"frames": 10001}, "frames"),
            ("scene.record", {"frames": "many"}, "frames"),
            ("scene.record", {"frames": 2.5}, "frames"),
            ("scene.record", {"frames": 1, "label": 7}, "label"),
            ("scene.record", {"frames": 1, "label": "x" * 201}, "label"),
            ("scene.record", {"frames": 1, "width": "424"}, "width"),
            ("scene.record", {"frames": 1, "fps": "90"}, "fps"),
            ("scene.list", {"state": 3}, "state"),
            ("scene.list", {"offset": -1}, "offset"),
            ("events.subscribe", {"topics": "scene"}, "topics"),
            ("events.subscribe", {"topics": [1]}, "topic"),
            ("events.subscribe", {"topics": ["scene", "weather"]}, "topic"),
            ("device.info", {"serial": ["x"]}, "serial"),
        ]
        for method, params, param in cases:
            self.assertCallFails(c, method, params, INVALID_PARAMS, param=param)
            self.still_served("%s %r" % (method, params))
        # params that are not an object
        resp = c.request("scene.get", [1], id=9)
        self.assertEqual(resp.get("id"), 9, resp)
        self.assertIn(resp.get("error", {}).get("code"), (INVALID_PARAMS, INVALID_REQUEST), resp)
        resp = c.request("scene.get", "1", id=10)
        self.assertEqual(resp.get("id"), 10, resp)
        self.assertIn(resp.get("error", {}).get("code"), (INVALID_PARAMS, INVALID_REQUEST), resp)
        # a 200-byte label is fine; nothing above was recorded
        self.assertEqual(c.call("scene.list")["total"], 0, "a rejected scene.record left a scene")
        sid, _, res, _ = self.record(self.d, frames=1, label="y" * 200)
        self.assertEqual(res["label"], "y" * 200)

    def test_notification_gets_no_reply(self):
        c = self.c
        c.send_raw(b'{"jsonrpc":"2.0","method":"daemon.status"}\n')
        c.send_raw(b'{"jsonrpc":"2.0","method":"no.such.method","params":{}}\n')
        c.send_raw(b'{"jsonrpc":"2.0","method":"scene.get","params":{"id":"x"}}\n')
        resp = c.request("daemon.status", id=501)
        self.assertEqual(resp.get("id"), 501, "a notification was answered: %r" % resp)
        self.assertIn("result", resp)
        # a notification is executed: delete a scene without an id
        sid, _, _, _ = self.record(self.d, frames=1, label="n")
        c.send_raw(json.dumps({"jsonrpc": "2.0", "method": "scene.delete",
                               "params": {"id": sid}}).encode() + b"\n")
        resp = c.request("scene.get", {"id": sid}, id=502)
        self.assertEqual(resp.get("id"), 502, resp)
        self.assertRpcError(resp, NOT_FOUND, id=502, msg="the notification scene.delete was not executed")
        self.still_served("notifications")

    def test_framing(self):
        c = self.c
        # blank lines are ignored; several requests in one write are answered in order
        c.send_raw(b'\n\n{"jsonrpc":"2.0","id":1,"method":"daemon.status"}\n\n'
                   b'{"jsonrpc":"2.0","id":2,"method":"scene.get","params":{"id":424242}}\n'
                   b'{"jsonrpc":"2.0","id":3,"method":"device.list"}\n')
        r1, r2, r3 = c.read_message(), c.read_message(), c.read_message()
        self.assertEqual([r.get("id") for r in (r1, r2, r3)], [1, 2, 3])
        self.assertIn("result", r1)
        self.assertRpcError(r2, NOT_FOUND, id=2)
        self.assertIn("result", r3)
        # a request arriving a few bytes at a time
        req = b'{"jsonrpc":"2.0","id":"slow","method":"daemon.status"}\n'
        for i in range(0, len(req), 7):
            c.send_raw(req[i:i + 7])
            self.still_served("a partial line")
        r = c.read_message()
        self.assertEqual(r.get("id"), "slow")
        self.assertIn("result", r)
        # whitespace inside the JSON is fine (the limit is far away here)
        r = self.raw(c, b'{ "jsonrpc" : "2.0" ,\t"id" : 4 , "method" : "daemon.status" }\r\n')
        self.assertEqual(r.get("id"), 4, r)
        self.assertIn("result", r)

    def test_disconnect_mid_request(self):
        for _ in range(3):
            k = RpcClient(self.d.sock)
            k.send_raw(b'{"jsonrpc":"2.0","id":1,"method":"daemo')
            k.close()
            self.still_served("a client closing mid-line")
        # closing right after a request, before reading its (large) response
        sid, _, _, _ = self.record(self.d, frames=2, label="big")
        for _ in range(3):
            k = RpcClient(self.d.sock)
            k.send_raw(json.dumps({"jsonrpc": "2.0", "id": 1, "method": "scene.export",
                                   "params": {"id": sid, "count": 2}}).encode() + b"\n"
                       + json.dumps({"jsonrpc": "2.0", "id": 2, "method": "scene.frame",
                                     "params": {"id": sid, "index": 0}}).encode() + b"\n")
            k.close()
            self.still_served("a client closing before reading its response")

    def test_half_close(self):
        # `echo REQUEST | socat - UNIX-CONNECT:SOCK`: the client shuts down its writing side
        # after a complete request and still gets the answer
        k = RpcClient(self.d.sock)
        self.addCleanup(k.close)
        k.send_raw(b'{"jsonrpc":"2.0","id":8,"method":"daemon.status"}\n')
        k.sock.shutdown(socket.SHUT_WR)
        r = k.read_message()
        self.assertEqual(r.get("id"), 8)
        self.still_served("half-close")


class OversizeLine(RsdTestCase):
    def test_too_large(self):
        d = self.start_daemon(extra_args=["--max-line", "65536"])
        other = self.client(d)
        # just below the limit: fine
        c = self.client(d)
        pad = b" " * 60000
        r = c.send_raw(b'{"jsonrpc":"2.0","id":1,"method":"daemon.status"' + pad + b'}\n')
        r = c.read_message()
        self.assertEqual(r.get("id"), 1, r)
        self.assertIn("result", r)
        # 100 KB without a newline
        big = RpcClient(d.sock)
        self.addCleanup(big.close)
        try:
            big.send_raw(b'{"jsonrpc":"2.0","id":2,"method":"daemon.status","params":{"x":"'
                         + b"a" * 100000)
        except (BrokenPipeError, ConnectionResetError):
            pass   # closed while we were still writing: the error must be readable anyway
        r = big.read_message()
        self.assertRpcError(r, TOO_LARGE, id=None)
        data = big.read_until_closed()
        self.assertEqual(data.strip(), b"", "data after the too_large error: %r" % data[:200])
        self.assertTrue(d.alive())
        self.assertEqual(other.call("daemon.status")["pid"], d.pid)
        # an over-long line that does end with a newline
        big2 = RpcClient(d.sock)
        self.addCleanup(big2.close)
        try:
            big2.send_raw(b'{"jsonrpc":"2.0","id":3,"method":"daemon.status"' + b" " * 70000 + b"}\n")
        except (BrokenPipeError, ConnectionResetError):
            pass
        r = big2.read_message()
        self.assertRpcError(r, TOO_LARGE, id=None)
        big2.read_until_closed()
        self.assertEqual(other.call("daemon.status")["pid"], d.pid)
        self.assertEqual(c.call("daemon.status")["pid"], d.pid, "an unrelated client was affected")


class TooManyClients(RsdTestCase):
    def test_max_clients(self):
        d = self.start_daemon(extra_args=["--max-clients", "2"])
        a = self.client(d)
        b = self.client(d)
        self.assertEqual(a.call("daemon.status")["clients"], 2)
        extra = RpcClient(d.sock)
        self.addCleanup(extra.close)
        r = extra.read_message()
        self.assertRpcError(r, rsdtest.TOO_MANY_CLIENTS, id=None)
        extra.read_until_closed()
        self.assertEqual(a.call("daemon.status")["clients"], 2)
        self.assertEqual(b.call("daemon.status")["pid"], d.pid)
        # a slot frees up when a client leaves
        b.close()
        rsdtest.poll_until(lambda: a.call("daemon.status")["clients"] == 1, what="clients == 1")
        with d.client() as c:
            self.assertEqual(c.call("daemon.status")["clients"], 2)


if __name__ == "__main__":
    rsdtest.main(needs_imaging=False)
