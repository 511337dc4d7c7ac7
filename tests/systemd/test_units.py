#!/usr/bin/env python3
"""systemd units: `systemd-analyze verify` must print nothing (it exits 0 even on unknown
keys and bad values, so any output is a failure), and the offline security score must stay
at the level the design promises."""
import os
import re
import shutil
import subprocess
import sys
import tempfile

build = os.environ["RSD_BUILD_DIR"]
src = os.environ["RSD_SOURCE_DIR"]
analyze = shutil.which("systemd-analyze")
if not analyze:
    print("systemd-analyze not installed; skipping")
    sys.exit(77)

failures = []
with tempfile.TemporaryDirectory() as tmp:
    rsdd = os.path.join(build, "daemon", "rsdd")
    with open(os.path.join(build, "systemd", "rsdd.service")) as f:
        service = f.read()
    # Verify checks that ExecStart exists: point it at the binary just built.
    service, n = re.subn(r"^ExecStart=\S+", "ExecStart=" + rsdd, service, flags=re.M)
    if n != 1:
        failures.append("rsdd.service has no single ExecStart= line")
    with open(os.path.join(tmp, "rsdd.service"), "w") as f:
        f.write(service)
    shutil.copy(os.path.join(src, "systemd", "rsdd.socket"), tmp)
    units = [os.path.join(tmp, u) for u in ("rsdd.service", "rsdd.socket")]
    p = subprocess.run([analyze, "verify", "--man=no", *units], capture_output=True, text=True, cwd=tmp)
    out = (p.stdout + p.stderr).strip()
    print("systemd-analyze verify:", p.returncode, out or "(no output)")
    if p.returncode != 0 or out:
        failures.append("systemd-analyze verify complained: " + out)

    p = subprocess.run([analyze, "security", "--offline=true", "--threshold=20", units[0]],
                       capture_output=True, text=True, cwd=tmp)
    m = re.search(r"Overall exposure level for rsdd.service: ([0-9.]+)", p.stdout)
    print("security:", m.group(0) if m else p.stdout[-300:])
    if p.returncode != 0 or not m or float(m.group(1)) > 2.0:
        failures.append("security exposure above 2.0: " + (m.group(1) if m else "unknown"))

    for key in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "StateDirectory=rsd",
                "RuntimeDirectory=rsd", "DevicePolicy=closed", "DeviceAllow=char-usb_device rw",
                "ProtectSystem=strict", "NoNewPrivileges=yes", "RestrictAddressFamilies=AF_UNIX AF_NETLINK"):
        if key not in service:
            failures.append("rsdd.service lacks " + key)
    with open(os.path.join(src, "systemd", "rsdd.socket")) as f:
        sock = f.read()
    for key in ("ListenStream=/run/rsd/rsd.sock", "SocketMode=0660", "SocketGroup=rsd"):
        if key not in sock:
            failures.append("rsdd.socket lacks " + key)
    with open(os.path.join(src, "systemd", "60-rsd.rules")) as f:
        rules = f.read()
    for pid in ("0ad3", "0b07"):
        if pid not in rules:
            failures.append("udev rule lacks product id " + pid)

for f in failures:
    print("FAIL:", f)
sys.exit(1 if failures else 0)
