#!/usr/bin/python3
"""proto/PROTOCOL.md is the contract: the methods rsdd dispatches (`rsdd --list-methods`)
are exactly the `### name` headings of its "Methods" section, every one of them is
exercised by some integration test, and its error table agrees with proto/errors.h."""
import sys

sys.dont_write_bytecode = True
import glob
import os
import re
import subprocess
import unittest

import rsdtest

HERE = os.path.dirname(os.path.abspath(__file__))


def documented_methods():
    with open(rsdtest.PROTOCOL_MD, encoding="utf-8") as f:
        text = f.read()
    m = re.search(r"^## Methods\s*$(.*?)(?=^## |\Z)", text, re.M | re.S)
    if not m:
        raise AssertionError("PROTOCOL.md has no '## Methods' section")
    return re.findall(r"^### +(\S+)\s*$", m.group(1), re.M), text


def listed_methods():
    p = subprocess.run([rsdtest.RSDD, "--list-methods"], stdin=subprocess.DEVNULL,
                       capture_output=True, text=True, timeout=rsdtest.T_START)
    if p.returncode != 0:
        raise AssertionError("rsdd --list-methods exited %d: %s" % (p.returncode, p.stderr))
    return [l.strip() for l in p.stdout.splitlines() if l.strip()], p


class ProtocolDoc(unittest.TestCase):
    def test_methods_match_doc(self):
        doc, _ = documented_methods()
        self.assertTrue(doc, "no method headings found")
        self.assertEqual(len(doc), len(set(doc)), "a method documented twice: %r" % doc)
        listed, p = listed_methods()
        self.assertTrue(listed, "rsdd --list-methods printed nothing (stderr: %r)" % p.stderr)
        self.assertEqual(len(listed), len(set(listed)), "--list-methods repeats a name: %r" % listed)
        for name in listed:
            self.assertRegex(name, r"^[a-z][a-z0-9_]*(\.[a-z][a-z0-9_]*)+$",
                             "odd method name in --list-methods output: %r" % name)
        undocumented = sorted(set(listed) - set(doc))
        missing = sorted(set(doc) - set(listed))
        self.assertEqual(undocumented, [], "dispatched but not documented in PROTOCOL.md")
        self.assertEqual(missing, [], "documented in PROTOCOL.md but not dispatched by rsdd")

    def test_every_method_is_tested(self):
        doc, _ = documented_methods()
        listed, _ = listed_methods()
        me = os.path.abspath(__file__)
        sources = {}
        for path in glob.glob(os.path.join(HERE, "test_*.py")):
            if os.path.abspath(path) != me:
                with open(path, encoding="utf-8") as f:
                    sources[os.path.basename(path)] = f.read()
        self.assertTrue(sources)
        untested = sorted(name for name in set(doc) | set(listed)
                          if not any('"%s"' % name in s or "'%s'" % name in s
                                     for s in sources.values()))
        self.assertEqual(untested, [], "methods no integration test calls (by quoted name)")

    def test_error_table_matches_errors_h(self):
        _, text = documented_methods()
        m = re.search(r"^## Errors\s*$(.*?)(?=^## |\Z)", text, re.M | re.S)
        self.assertIsNotNone(m, "PROTOCOL.md has no '## Errors' section")
        doc = {int(code): name for code, name in
               re.findall(r"^\|\s*(-\d+)\s*\|\s*`([a-z_]+)`\s*\|", m.group(1), re.M)}
        with open(rsdtest.ERRORS_H, encoding="utf-8") as f:
            h = f.read()
        hdr = {int(v): k for k, v in re.findall(r"\bRSD_RPC_([A-Z_]+)\s*=\s*(-\d+)", h)}
        self.assertEqual(sorted(doc), sorted(hdr), "error codes in PROTOCOL.md vs errors.h")
        for code, name in doc.items():
            self.assertEqual(name, hdr[code].lower(), "name of %d" % code)
        # and the tests' own table
        self.assertEqual(doc, rsdtest.ERROR_NAMES)


if __name__ == "__main__":
    rsdtest.main(needs_imaging=False)
