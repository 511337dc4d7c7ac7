#!/usr/bin/python3
"""rsdctl exit codes: 0 ok, 1 daemon error, 2 cannot connect / protocol error, 3 usage."""
import sys

sys.dont_write_bytecode = True
import os
import socket
import threading
import unittest

import rsdtest
from rsdtest import RsdTestCase


class ExitCodes(RsdTestCase):
    def test_exit_codes(self):
        d = self.start_daemon()
        self.assertCtl(d.rsdctl("status"), 0)
        # 1: the daemon answered with an error
        for args in (["scene", "show", 987654], ["scene", "delete", 987654],
                     ["scene", "cancel", 987654], ["scene", "export", 987654,
                                                   os.path.join(d.dir, "x")]):
            res = d.rsdctl(*args)
            self.assertEqual(res.rc, 1, repr(res))
            self.assertTrue(res.stderr.strip(), "no message: %r" % res)
            res = d.rsdctl(*args, json_out=True)
            self.assertEqual(res.rc, 1, repr(res))
        # 3: usage errors (nothing is sent)
        for args in ([], ["frobnicate"], ["scene"], ["scene", "show"], ["scene", "show", "abc"],
                     ["scene", "frobnicate"], ["device", "frobnicate"], ["scene", "record", "--bogus"]):
            res = d.rsdctl(*args)
            self.assertEqual(res.rc, 3, repr(res))
        self.assertEqual(self.client(d).call("scene.list")["total"], 0)
        # 2: nobody listening
        missing = os.path.join(d.dir, "nobody.sock")
        for args in (["device", "list"], ["scene", "list"], ["scene", "record", "--frames", 1]):
            res = rsdtest.rsdctl(args, socket_path=missing)
            self.assertEqual(res.rc, 2, repr(res))
            self.assertTrue(res.stderr.strip(), repr(res))

    def test_status_cannot_connect(self):
        # `status` is the exception (conventions, systemctl-like): 3 = "rsdd is not running".
        d = rsdtest.Daemon()   # only for its temporary directory
        self.addCleanup(d.remove)
        res = rsdtest.rsdctl(["status"], socket_path=os.path.join(d.dir, "nobody.sock"))
        self.assertEqual(res.rc, 3, repr(res))
        self.assertIn("not running", res.stderr)

    def test_protocol_error(self):
        # A peer that is not rsdd: it answers with a line that is not JSON.
        d = rsdtest.Daemon()   # only for its temporary directory
        self.addCleanup(d.remove)
        path = os.path.join(d.dir, "garbage.sock")
        srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        srv.bind(path)
        srv.listen(4)
        srv.settimeout(rsdtest.T_RPC)
        self.addCleanup(srv.close)

        def serve():
            try:
                conn, _ = srv.accept()
                conn.settimeout(rsdtest.T_RPC)
                conn.recv(65536)
                conn.sendall(b"HTTP/1.0 400 Bad Request\r\n\r\n")
                conn.close()
            except OSError:
                pass
        t = threading.Thread(target=serve, daemon=True)
        t.start()
        res = rsdtest.rsdctl(["status"], socket_path=path, timeout=rsdtest.T_RPC)
        t.join(5)
        self.assertEqual(res.rc, 2, repr(res))


if __name__ == "__main__":
    rsdtest.main(needs_imaging=False)
