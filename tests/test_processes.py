"""sim.processes: stopping a child (SIGTERM, then SIGKILL after the grace) and starting a
router its clients can meet, with real processes."""
from __future__ import annotations

import socket
import subprocess
import sys
import time

import pytest

from agent.errors import RunFailed
from sim.processes import ProcessGroup, free_ports, read_events, start_router, stop_process


def _sleeper(on_sigterm: str) -> subprocess.Popen:
    """A Python child that handles SIGTERM with ``on_sigterm`` (a handler expression), then
    sleeps a minute; returned once its handler is in place."""
    code = ("import signal, sys, time\n"
            f"signal.signal(signal.SIGTERM, {on_sigterm})\n"
            "print('ready', flush=True)\n"
            "time.sleep(60)")
    process = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert process.stdout.readline().strip() == "ready"
    return process


def test_a_process_that_exits_on_sigterm_is_stopped_by_it():
    process = _sleeper("lambda *_: sys.exit(7)")
    assert stop_process(process, 10.0) == 7  # its own exit status: SIGTERM, not SIGKILL


def test_a_process_that_ignores_sigterm_is_killed_after_the_grace():
    process = _sleeper("signal.SIG_IGN")
    started = time.monotonic()
    assert stop_process(process, 0.5) == -9  # SIGKILL
    assert 0.5 <= time.monotonic() - started < 5.0


def test_a_finished_process_keeps_its_status(tmp_path):
    group = ProcessGroup()
    child = group.start("done", [sys.executable, "-c", "raise SystemExit(3)"], tmp_path / "done.log")
    child.process.wait(10)
    assert group.stop(child) == 3
    assert child.log_file.closed


def test_a_router_is_returned_once_it_listens_and_a_client_opened_then_meets_it(tmp_path):
    import zenoh

    from agent.transport import TransportConfig, build_zenoh_config

    group = ProcessGroup()
    endpoint = f"tcp/127.0.0.1:{free_ports(1)[0]}"
    try:
        router = start_router(group, endpoint, tmp_path / "router.log")
        assert router.process.poll() is None
        assert [e["endpoints"] for e in read_events(router.log_path) if e.get("event") == "listening"] == [[endpoint]]
        # a client opens at once (it would raise "Unable to connect" with no router there)
        config = TransportConfig(mode="client", connect=(endpoint,), multicast_scouting=False)
        with zenoh.open(build_zenoh_config(config)) as session:
            assert list(session.info.routers_zid())
    finally:
        group.stop_all()


def test_a_router_that_cannot_listen_fails_naming_its_endpoint_and_log(tmp_path):
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    endpoint = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
    group = ProcessGroup()
    try:
        with pytest.raises(RunFailed, match=f"the router did not open on {endpoint} .*router.log"):
            start_router(group, endpoint, tmp_path / "router.log", timeout_s=20.0)
    finally:
        group.stop_all()
        taken.close()
