"""Network-namespace harness: one namespace per node on a Linux bridge, kernel packet loss.

Root only (``ip`` from iproute2 and ``nft`` from nftables)::

    with NetnsLab(["a", "b", "c"]) as lab:          # 3 namespaces on one bridge
        lab.set_loss(30)                             # every namespace drops 30 % of input
        proc = lab.popen("b", [sys.executable, "-c", "..."])
        lab.run("a", ["ping", "-c1", lab.address("b")])

Layout of one lab (``<tok>`` is 4 random hex digits, unique per lab):

- a hub namespace ``tether7-<pid>-<tok>`` holding the bridge ``br0``. The bridge is NOT in
  the host namespace on purpose: hosts with Docker set ``bridge-nf-call-iptables`` and a
  FORWARD policy of drop, which would silently eat all bridged traffic; the hub namespace
  has no firewall, and nothing of the lab touches the host's interfaces or rules;
- per node: a namespace ``tether7-<pid>-<tok>-<node>``, a veth pair (``port<i>`` on the
  bridge, ``eth0`` inside) with address ``10.77.<S>.<i+1>/24`` (``S`` random per lab; labs
  are isolated from each other anyway) and a route for multicast (Zenoh scouting);
- per node namespace an nftables table ``inet tether_loss`` whose input chain drops packets
  arriving on ``eth0`` with ``numgen random mod 100 < P`` (P in percent; loopback inside
  a namespace is never dropped), with a kernel counter of the drops and counters of what
  got through by protocol (TCP: the reliable link; UDP: QUIC, whose datagrams carry states).

Cleanup is complete even when the body raises: processes started with :meth:`popen` are
killed (their whole process group), every process left in the namespaces is killed, and the
namespaces (with their veth pairs and the bridge) are deleted. Before building,
:func:`cleanup_stale` removes namespaces of earlier runs whose creating process is dead (the
pid is in the name), so a crashed run never blocks later ones and concurrent runs are left
alone.

Also a tiny Zenoh probe, runnable inside namespaces (``python -m sim.lab.netns sub|pub ...``),
to measure the delivery rate of plain pub/sub under a given kernel loss.
"""
from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from typing import Iterator, Sequence

PREFIX = "tether7"
"""Every namespace of this harness is named ``tether7-<pid>-<tok>-<node>``."""
NFT_TABLE = "tether_loss"


def missing_requirements() -> str | None:
    """Why the harness cannot run here (None if it can): root, ``ip`` and ``nft``."""
    if sys.platform != "linux":
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return "network namespaces and nftables need root (run `make test-netns` as root)"
    for tool, package in (("ip", "iproute2"), ("nft", "nftables")):
        if shutil.which(tool) is None:
            return f"`{tool}` not found (apt-get install {package})"
    probe = f"{PREFIX}-probe-{os.getpid()}-{secrets.token_hex(2)}"
    try:
        _sh(["ip", "netns", "add", probe])
        try:
            _sh(["ip", "netns", "exec", probe, "nft", "list", "tables"])
        finally:
            _sh(["ip", "netns", "del", probe], check=False)
    except subprocess.CalledProcessError as error:
        return f"cannot create a network namespace or use nftables in it: {error.stderr.strip()}"
    return None


def _sh(cmd: Sequence[str], check: bool = True, timeout: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run(list(cmd), check=check, capture_output=True, text=True, timeout=timeout)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def cleanup_stale() -> list[str]:
    """Delete namespaces of this harness whose creating process is dead.
    Returns what was deleted."""
    removed = []
    listing = _sh(["ip", "netns", "list"], check=False).stdout
    for line in listing.splitlines():
        name = line.split()[0] if line.split() else ""
        match = re.match(rf"^{PREFIX}-(?:probe-)?(\d+)-", name)
        if match and not _pid_alive(int(match.group(1))):
            _kill_namespace_processes(name)
            _sh(["ip", "netns", "del", name], check=False)
            removed.append(name)
    return removed


def _kill_namespace_processes(name: str) -> None:
    pids = _sh(["ip", "netns", "pids", name], check=False).stdout.split()
    for pid in pids:
        try:
            os.kill(int(pid), signal.SIGKILL)
        except (ProcessLookupError, ValueError):
            pass


class NetnsLab:
    """Namespaces on one bridge with per-namespace kernel packet loss (a context manager).

    :param nodes: node names (letters, digits, ``-``; at most 200 nodes).
    """

    def __init__(self, nodes: Sequence[str], tcp_rto_min_ms: int | None = None) -> None:
        if not nodes or len(nodes) > 200 or len(set(nodes)) != len(nodes):
            raise ValueError("need 1-200 distinct node names")
        for node in nodes:
            if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9-]{0,30}", node):
                raise ValueError(f"bad node name {node!r}")
        self.nodes = list(nodes)
        self.tcp_rto_min_ms = tcp_rto_min_ms
        self.token = secrets.token_hex(2)
        self.hub = f"{PREFIX}-{os.getpid()}-{self.token}"
        self.subnet: int | None = None
        self.namespaces = {n: f"{PREFIX}-{os.getpid()}-{self.token}-{n}" for n in self.nodes}
        self.loss_percent = {n: 0 for n in self.nodes}
        self._processes: list[subprocess.Popen] = []
        self._built = False

    # ---------------------------------------------------------------- lifecycle

    def __enter__(self) -> "NetnsLab":
        try:
            self.build()
        except BaseException:
            self.teardown()
            raise
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.teardown()

    def build(self) -> None:
        cleanup_stale()
        self.subnet = 1 + secrets.randbelow(254)
        self._built = True
        hub = self.hub
        _sh(["ip", "netns", "add", hub])
        _sh(["ip", "-n", hub, "link", "add", "br0", "type", "bridge", "stp_state", "0", "forward_delay", "0"])
        _sh(["ip", "-n", hub, "link", "set", "br0", "up"])
        _sh(["ip", "-n", hub, "link", "set", "lo", "up"])
        for index, node in enumerate(self.nodes):
            ns = self.namespaces[node]
            port = f"port{index}"
            _sh(["ip", "netns", "add", ns])
            _sh(["ip", "-n", hub, "link", "add", port, "type", "veth", "peer", "name", "eth0", "netns", ns])
            _sh(["ip", "-n", hub, "link", "set", port, "master", "br0"])
            _sh(["ip", "-n", hub, "link", "set", port, "up"])
            _sh(["ip", "-n", ns, "addr", "add", f"{self.address(node)}/24", "dev", "eth0"])
            _sh(["ip", "-n", ns, "link", "set", "eth0", "up"])
            _sh(["ip", "-n", ns, "link", "set", "lo", "up"])
            _sh(["ip", "-n", ns, "route", "add", "224.0.0.0/4", "dev", "eth0"])
            if self.tcp_rto_min_ms is not None:
                # A robot LAN's RTT is ~1 ms: Linux's 200 ms minimum retransmission timeout
                # turns every lost segment into 2+ ticks of delay; a route may lower it.
                _sh(["ip", "-n", ns, "route", "replace", f"10.77.{self.subnet}.0/24", "dev", "eth0",
                     "proto", "kernel", "scope", "link", "src", self.address(node),
                     "rto_min", f"{self.tcp_rto_min_ms}ms"])
            self._install_loss(node, 0)

    def teardown(self) -> None:
        for proc in self._processes:
            _kill_group(proc)
        self._processes.clear()
        if not self._built:
            return
        for ns in [*self.namespaces.values(), self.hub]:
            _kill_namespace_processes(ns)
            _sh(["ip", "netns", "del", ns], check=False)
        self._built = False

    # ------------------------------------------------------------------- queries

    def address(self, node: str) -> str:
        """IPv4 address of a node's ``eth0``."""
        return f"10.77.{self.subnet}.{self.nodes.index(node) + 1}"

    def exec_prefix(self, node: str) -> list[str]:
        """Command prefix that runs a command inside the node's namespace."""
        return ["ip", "netns", "exec", self.namespaces[node]]

    # -------------------------------------------------------------- packet loss

    def _install_loss(self, node: str, percent: int, exempt: Sequence[str] = ()) -> None:
        if not 0 <= percent <= 100:
            raise ValueError("loss is a percentage 0-100")
        # No verdict at 0 %: what arrives still passes the protocol counters below.
        rule = f"numgen random mod 100 < {percent} counter drop" if percent > 0 else "counter"
        if exempt:  # packets from these nodes (e.g. the measuring monitor) are never dropped
            rule = f"ip saddr != {{ {', '.join(self.address(n) for n in exempt)} }} {rule}"
        script = (
            f"table inet {NFT_TABLE}\n"
            f"delete table inet {NFT_TABLE}\n"
            f"table inet {NFT_TABLE} {{\n"
            f"  chain input {{\n"
            f"    type filter hook input priority -10; policy accept;\n"
            f'    iifname "eth0" {rule}\n'
            # What got through, by protocol: TCP (reliable traffic) and UDP (QUIC: states).
            f'    iifname "eth0" meta l4proto tcp counter\n'
            f'    iifname "eth0" meta l4proto udp counter\n'
            f"  }}\n"
            f"}}\n"
        )
        subprocess.run(self.exec_prefix(node) + ["nft", "-f", "-"], input=script, text=True,
                       check=True, capture_output=True)
        self.loss_percent[node] = percent

    def set_loss(self, percent: int, nodes: Sequence[str] | None = None, exempt: Sequence[str] = ()) -> None:
        """Drop ``percent`` % of packets arriving at each of ``nodes`` (default: all),
        except packets sent by the ``exempt`` nodes."""
        for node in nodes if nodes is not None else self.nodes:
            self._install_loss(node, percent, exempt)

    def ruleset(self, node: str) -> str:
        return _sh(self.exec_prefix(node) + ["nft", "list", "table", "inet", NFT_TABLE]).stdout

    def counters(self, node: str) -> dict[str, int]:
        """Packets that reached the loss rule of a node: ``{"dropped": n}`` or
        ``{"accepted": n}``, plus what passed it by protocol: ``tcp_packets``,
        ``tcp_bytes``, ``udp_packets``, ``udp_bytes`` (counters restart when the loss is
        changed)."""
        text = self.ruleset(node)
        counts: dict[str, int] = {}
        match = re.search(r"counter packets (\d+) bytes \d+ drop", text)
        if match:
            counts["dropped"] = int(match.group(1))
        else:  # 0 %: the loss rule only counts
            match = re.search(r'iifname "eth0" (?!meta l4proto)[^\n]*counter packets (\d+)', text)
            if match:
                counts["accepted"] = int(match.group(1))
        for proto, packets, size in re.findall(r"l4proto (tcp|udp) counter packets (\d+) bytes (\d+)", text):
            counts[f"{proto}_packets"], counts[f"{proto}_bytes"] = int(packets), int(size)
        return counts

    def partition(self, groups: Sequence[Sequence[str]]) -> None:
        """Cut the network between groups (each node still hears its own group)."""
        for group in groups:
            others = [self.address(n) for g in groups if g is not group for n in g]
            for node in group:
                ex = self.exec_prefix(node)
                script = "table inet tether_cut\ndelete table inet tether_cut\n"
                if others:
                    script += ("table inet tether_cut {\n  chain input {\n"
                               "    type filter hook input priority -20; policy accept;\n"
                               f"    ip saddr {{ {', '.join(others)} }} drop\n  }}\n}}\n")
                subprocess.run(ex + ["nft", "-f", "-"], input=script, text=True, check=True,
                               capture_output=True)

    def heal(self) -> None:
        """Undo :meth:`partition`."""
        for node in self.nodes:
            subprocess.run(self.exec_prefix(node) + ["nft", "-f", "-"], text=True, check=True,
                           capture_output=True,
                           input="table inet tether_cut\ndelete table inet tether_cut\n")

    # ------------------------------------------------------------------ commands

    def run(self, node: str, cmd: Sequence[str], timeout: float = 60.0, **kwargs) -> subprocess.CompletedProcess:
        """Run a command inside a node's namespace and wait for it (output captured)."""
        kwargs.setdefault("capture_output", True)
        kwargs.setdefault("text", True)
        return subprocess.run(self.exec_prefix(node) + list(cmd), timeout=timeout, **kwargs)

    def popen(self, node: str, cmd: Sequence[str], **kwargs) -> subprocess.Popen:
        """Start a command inside a node's namespace, in its own process group; it is
        killed at teardown if still running."""
        kwargs.setdefault("process_group", 0)
        proc = subprocess.Popen(self.exec_prefix(node) + list(cmd), **kwargs)
        self._processes.append(proc)
        return proc


def _kill_group(proc: subprocess.Popen) -> None:
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        pass


@contextmanager
def netns_lab(nodes: Sequence[str]) -> Iterator[NetnsLab]:
    """Function form of :class:`NetnsLab`."""
    with NetnsLab(nodes) as lab:
        yield lab


# ------------------------------------------------------------------ Zenoh probe
# python -m sim.lab.netns sub --listen udp/10.77.5.1:7447 --count 200 --window 6
# python -m sim.lab.netns pub --connect udp/10.77.5.1:7447 --count 200 --rate 100


def _probe_config(args) -> "object":
    from sim.lab import peer_config

    config = peer_config(args.listen, args.connect)
    for setting in args.set:
        key, _, value = setting.partition("=")
        config.insert_json5(key, value)
    return config


def _probe_main(argv: Sequence[str]) -> int:
    import argparse

    parser = argparse.ArgumentParser(prog="netns probe")
    parser.add_argument("role", choices=["pub", "sub"])
    parser.add_argument("--listen", action="append", default=[])
    parser.add_argument("--connect", action="append", default=[])
    parser.add_argument("--set", action="append", default=[], help="KEY=JSON5 Zenoh setting")
    parser.add_argument("--key", default="tether7/probe")
    parser.add_argument("--count", type=int, default=200)
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--window", type=float, default=10.0, help="sub: seconds to listen after the first sample")
    parser.add_argument("--wait", type=float, default=20.0, help="seconds to wait for the other side")
    parser.add_argument("--reliable", action="store_true")
    parser.add_argument("--go-on-stdin", action="store_true",
                        help="pub: after matching, print MATCHED and wait for a line; after sending, keep the "
                             "session open (samples still queued behind a TCP back-off get through) until a second line")
    args = parser.parse_args(argv)

    import zenoh

    session = zenoh.open(_probe_config(args))
    try:
        if args.role == "sub":
            seen: set[int] = set()
            first: list[float] = []
            last: list[float] = [0.0]
            delays: list[float] = []

            def on_sample(sample) -> None:
                try:
                    seq, sent, _ = sample.payload.to_bytes().split(b":", 2)
                    seen.add(int(seq))
                    delays.append(time.time() - float(sent))  # one host, one clock
                except ValueError:
                    return
                last[0] = time.monotonic()
                if not first:
                    first.append(last[0])

            session.declare_subscriber(args.key, on_sample)
            print("READY", flush=True)
            deadline = time.monotonic() + args.wait
            while not first and time.monotonic() < deadline:
                time.sleep(0.02)
            if first:
                end = first[0] + args.window
                while time.monotonic() < end and len(seen) < args.count:
                    time.sleep(0.02)
            span = round(last[0] - first[0], 3) if first else None
            delays.sort()

            def quantile_ms(q: float) -> float | None:
                return round(1000 * delays[min(len(delays) - 1, int(q * len(delays)))], 2) if delays else None

            print(json.dumps({"received": len(seen), "count": args.count, "span_s": span,
                              "delay_p50_ms": quantile_ms(0.5), "delay_p99_ms": quantile_ms(0.99)}), flush=True)
        else:
            reliability = zenoh.Reliability.RELIABLE if args.reliable else zenoh.Reliability.BEST_EFFORT
            # --reliable publishes as the e-stop does (never dropped), else as states do.
            congestion = zenoh.CongestionControl.BLOCK if args.reliable else zenoh.CongestionControl.DROP
            publisher = session.declare_publisher(args.key, reliability=reliability, congestion_control=congestion)
            deadline = time.monotonic() + args.wait
            while not publisher.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.02)
            matched = publisher.matching_status.matching
            # A short settle so the subscriber's declaration has been processed on both sides.
            time.sleep(0.3)
            if args.go_on_stdin:  # the caller changes the network, then says go
                print("MATCHED" if matched else "UNMATCHED", flush=True)
                sys.stdin.readline()
            sent_at = time.monotonic()
            period = 1.0 / args.rate
            start = time.monotonic()
            for seq in range(args.count):
                publisher.put(f"{seq}:{time.time():.6f}:".encode() + b"x" * 64)
                delay = start + (seq + 1) * period - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            send_s = time.monotonic() - sent_at
            print(json.dumps({"sent": args.count, "matched": bool(matched), "send_s": round(send_s, 3)}), flush=True)
            if args.go_on_stdin:
                sys.stdin.readline()  # the caller says stop once the subscriber is done
            else:
                time.sleep(0.5)
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(_probe_main(sys.argv[1:]))
