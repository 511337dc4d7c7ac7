#!/usr/bin/python3
"""Socket activation: rsdd started by systemd-socket-activate gets its listening socket as
fd 3 (LISTEN_FDS=1, LISTEN_FDNAMES=rpc) instead of --socket."""
import sys

sys.dont_write_bytecode = True
import os
import shutil
import signal
import unittest

import rsdtest
from rsdtest import RsdTestCase


@unittest.skipUnless(shutil.which("systemd-socket-activate")
                     or os.path.exists("/usr/bin/systemd-socket-activate"),
                     "systemd-socket-activate not installed")
class SocketActivation(RsdTestCase):
    def test_activated(self):
        d = self.start_daemon(socket_activation=True)
        first = d.activation_client          # the connection that made it start
        st = first.call("daemon.status")
        self.assertEqual(st["pid"], d.pid, "systemd-socket-activate execs rsdd in place")
        self.assertIn(st["socket"], (d.sock, "(socket activation)"), st)
        self.assertEqual(os.path.realpath(st["database"]), os.path.realpath(d.db))
        self.assertEqual(st["camera"]["state"], "attached")
        # more clients on the inherited socket, and rsdctl
        c = self.client(d)
        self.assertEqual(c.call("daemon.status")["clients"], 2)
        res = self.assertCtl(d.rsdctl("status", json_out=True))
        self.assertEqual(res.json["pid"], d.pid)
        sid, _, _, _ = self.record(d, frames=10, label="activated")
        self.assertEqual(c.call("scene.get", {"id": sid})["frames_stored"], 10)
        self.assertEqual(d.stop(signal.SIGTERM), 0)
        self.assertIn("STOPPING=1", d.notify_lines())


if __name__ == "__main__":
    rsdtest.main(needs_imaging=False)
