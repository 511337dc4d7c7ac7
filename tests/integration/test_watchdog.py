#!/usr/bin/python3
"""systemd's watchdog: with WATCHDOG_USEC set, rsdd sends WATCHDOG=1 from its loop, at least
twice per interval; without it, never. WATCHDOG_PID naming another process turns it off."""
import sys

sys.dont_write_bytecode = True
import unittest

import rsdtest
from rsdtest import RsdTestCase, poll_until


class Watchdog(RsdTestCase):
    def pings(self, d):
        return sum(1 for line in d.notify_lines() if line == "WATCHDOG=1")

    def test_pings_when_asked(self):
        d = self.start_daemon(env={"WATCHDOG_USEC": "200000"})
        poll_until(lambda: self.pings(d) >= 5, what="five WATCHDOG=1 pings")
        # the loop keeps pinging while it records
        c = self.client(d)
        before = self.pings(d)
        c.call("events.subscribe", {"topics": ["scene"]})
        sid = c.call("scene.record", {"frames": 20})["scene_id"]
        c.collect_until(lambda m: m.get("method") == "scene.state" and m["params"]["scene_id"] == sid
                        and m["params"]["state"] == "complete")
        poll_until(lambda: self.pings(d) > before, what="pings during and after a recording")

    def test_silent_without_watchdog(self):
        d = self.start_daemon(env={"WATCHDOG_USEC": "200000", "WATCHDOG_PID": "1"})
        c = self.client(d)
        for _ in range(10):   # plenty of loop iterations
            c.call("daemon.status")
        d.stop()
        self.assertIn("READY=1", d.notify_lines())
        self.assertEqual(self.pings(d), 0, d.notify_lines())


if __name__ == "__main__":
    rsdtest.main(needs_imaging=False)
