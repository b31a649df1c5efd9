"""Hosts for tests: Linux network namespaces joined by veth pairs on one bridge.

Each host is a namespace with ``lo`` and ``eth0`` (198.18.7.<i>/24, RFC 2544's benchmark
range: not routed anywhere); the bridge lives in a namespace of its own, so no interface
of the machine's own namespace is touched and nothing a host sends can leave the bridge.
Every name carries the creating process's pid: namespaces left by a test process that died
are removed by the next one (:func:`remove_stale`). Needs root and ``ip`` (iproute2).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess

SUBNET = "198.18.7"
_NAME = re.compile(r"^cst(\d+)[a-z]+$")


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


def cannot_make_namespaces() -> str | None:
    """Why no namespaces can be made here (a skip reason), or None."""
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"cst{os.getpid()}probe"
    made = _ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"`ip netns add` failed: {made.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


def remove_stale() -> None:
    """Delete the namespaces of test processes that no longer run."""
    listed = _ip("netns", "list", check=False).stdout.split()
    for name in listed:
        m = _NAME.match(name)
        if m and not os.path.exists(f"/proc/{m.group(1)}"):
            _ip("netns", "del", name, check=False)


class Hosts:
    """``with Hosts(['sim', 'models', 'learners']) as hosts:`` three hosts on one bridge.

    ``hosts.prefix(name)`` is the command prefix that runs a command on a host
    (``ip netns exec <ns>``), ``hosts.address(name)`` its address, ``hosts.link(name,
    up=False)`` takes its cable out (the bridge side of its veth pair), ``hosts.traffic(name)``
    the bytes the bridge sent to it. Leaving the block deletes every namespace (and with
    them the veth pairs and the bridge), also after a failure.
    """

    def __init__(self, names: list[str]):
        self.tag = f"cst{os.getpid()}"
        self.names = list(names)
        self.switch = f"{self.tag}sw"
        self.made: list[str] = []

    def ns(self, name: str) -> str:
        return f"{self.tag}{re.sub('[^a-z]', '', name)}"

    def _port(self, name: str) -> str:
        # interface names have at most 15 characters: "cst" + pid (<= 7 digits) + 2
        return f"{self.tag}{self.names.index(name)}b"

    def address(self, name: str) -> str:
        return f"{SUBNET}.{self.names.index(name) + 1}"

    def prefix(self, name: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns(name)]

    def __enter__(self) -> Hosts:
        try:
            self._make()
        except BaseException:
            self.close()
            raise
        return self

    def _make(self) -> None:
        remove_stale()
        for ns in [self.switch] + [self.ns(n) for n in self.names]:
            _ip("netns", "add", ns)
            self.made.append(ns)
        _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.switch, "link", "set", "br0", "up")
        for name in self.names:
            ns, port, peer = self.ns(name), self._port(name), self._port(name)[:-1] + "a"
            _ip("link", "add", peer, "type", "veth", "peer", "name", port)
            _ip("link", "set", peer, "netns", ns)
            _ip("link", "set", port, "netns", self.switch)
            _ip("-n", ns, "link", "set", peer, "name", "eth0")
            _ip("-n", ns, "addr", "add", f"{self.address(name)}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", self.switch, "link", "set", port, "master", "br0", "up")

    def link(self, name: str, up: bool) -> None:
        _ip("-n", self.switch, "link", "set", self._port(name), "up" if up else "down")

    def traffic(self, name: str) -> int:
        """Bytes the bridge sent to host ``name`` so far."""
        stats = _ip("-n", self.switch, "-s", "-j", "link", "show", self._port(name)).stdout
        return int(json.loads(stats)[0]["stats64"]["tx"]["bytes"])

    def routes(self, name: str) -> list[str]:
        return _ip("-n", self.ns(name), "route", "show").stdout.strip().splitlines()

    def close(self) -> None:
        for ns in reversed(self.made):
            _ip("netns", "del", ns, check=False)
        self.made.clear()

    def __exit__(self, *exc: object) -> None:
        self.close()
