"""beamcald under a stand-in for systemd's service manager: the sd_notify protocol over a Unix
datagram socket in $NOTIFY_SOCKET (READY=1 only after the socket is bound and the table loaded,
WATCHDOG=1 from the main loop, RELOADING=1 then READY=1 around SIGHUP, STOPPING=1), and the
watchdog not fed while the main loop stalls (the process stopped with SIGSTOP: the daemon is
single-threaded, so nothing else can feed it). systemd itself is not PID 1 here; the units are
checked with systemd-analyze where it exists (test_package.py)."""
import os
import signal
import socket
import subprocess
import time

import pytest

from _daemon import Sink, VECTORS, binary, free_port, packets

TABLES = VECTORS / "tables"


class Manager:
    """The service manager's end of NOTIFY_SOCKET: every datagram with its arrival time."""

    def __init__(self, path, abstract=False):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.name = ("\0" + path) if abstract else str(path)
        self.env = ("@" + path) if abstract else str(path)
        self.sock.bind(self.name)
        self.sock.settimeout(0.05)
        self.messages = []

    def poll(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data = self.sock.recv(4096)
            except socket.timeout:
                continue
            self.messages.append((time.monotonic(), data.decode()))

    def wait_for(self, text, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if any(text in m for _, m in self.messages):
                return True
            self.poll(0.05)
        return False

    def close(self):
        self.sock.close()


def _start(manager, *extra, watchdog_usec=None, table=TABLES / "identity.bcal", listen=None):
    sink = Sink()
    env = dict(os.environ, NOTIFY_SOCKET=manager.env)
    if watchdog_usec:
        env["WATCHDOG_USEC"] = str(watchdog_usec)
    listen = listen or f"127.0.0.1:{free_port()}"
    proc = subprocess.Popen([str(binary("beamcald")), "--table", str(table), "--listen", listen,
                             "--forward", sink.addr, *map(str, extra)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, sink, listen


def _stop(proc, sig=signal.SIGTERM):
    if sig is not None and proc.poll() is None:
        proc.send_signal(sig)
    out, err = proc.communicate(timeout=20)
    return proc.returncode, out, err


def test_ready_after_bind_and_table_then_reload_and_stopping(tmp_path):
    m = Manager(tmp_path / "notify")
    proc, sink, listen = _start(m)
    try:
        assert m.wait_for("READY=1", 15), m.messages
        # READY=1 means bound: a datagram sent now is received and corrected
        host, port = listen.rsplit(":", 1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for p in packets("single_all_lasers"):
                s.sendto(p, (host, int(port)))
        ready = [msg for _, msg in m.messages if "READY=1" in msg][0]
        assert "STATUS=running" in ready and "id c852a080" in ready
        proc.send_signal(signal.SIGHUP)
        assert m.wait_for("RELOADING=1", 10), m.messages
        assert m.wait_for("MONOTONIC_USEC=", 1)
        n_ready = lambda: sum("READY=1" in msg for _, msg in m.messages)
        end = time.monotonic() + 10
        while n_ready() < 2 and time.monotonic() < end:
            m.poll(0.05)
        assert n_ready() == 2, m.messages
        sink.drain()
    finally:
        rc, out, err = _stop(proc)
        m.poll(0.3)
        m.close()
        sink.close()
    assert rc == 0, err
    assert any("STOPPING=1" in msg for _, msg in m.messages)
    assert '"packets_in":%d' % len(packets("single_all_lasers")) in out
    # no watchdog without WATCHDOG_USEC
    assert not any("WATCHDOG=1" in msg for _, msg in m.messages)


def test_no_ready_when_the_table_is_refused(tmp_path):
    m = Manager(tmp_path / "notify")
    bad = tmp_path / "bad.bcal"
    bad.write_bytes(b"not a table")
    proc, sink, _ = _start(m, table=bad)
    rc, _, err = _stop(proc, None)
    m.poll(0.2)
    m.close()
    sink.close()
    assert rc == 1 and "refus" in err
    assert not any("READY=1" in msg for _, msg in m.messages)


def test_no_ready_when_the_socket_cannot_be_bound(tmp_path):
    m = Manager(tmp_path / "notify")
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("127.0.0.1", 0))
    proc, sink, _ = _start(m, listen=f"127.0.0.1:{blocker.getsockname()[1]}")
    rc, _, err = _stop(proc, None)
    blocker.close()
    m.poll(0.2)
    m.close()
    sink.close()
    assert rc != 0 and "bind" in err
    assert not any("READY=1" in msg for _, msg in m.messages)


def test_watchdog_is_fed_from_the_main_loop_and_stops_when_it_stalls(tmp_path):
    """WATCHDOG_USEC=400000: pings at least every 0.2 s plus the loop's 0.1 s receive timeout
    while idle; none at all while the process is stopped (the stall stand-in), then again."""
    m = Manager("beamcald-test-%d" % os.getpid(), abstract=True)  # '@' abstract name, as systemd may use
    proc, sink, _ = _start(m, watchdog_usec=400_000)
    try:
        assert m.wait_for("READY=1", 15), m.messages
        m.poll(2.0)
        pings = [t for t, msg in m.messages if msg == "WATCHDOG=1"]
        assert len(pings) >= 3, m.messages  # ~7 expected in 2 s; a loaded machine may delay some
        proc.send_signal(signal.SIGSTOP)
        time.sleep(0.3)                      # a ping in flight before the stop arrives
        m.poll(0.1)
        stalled_from = time.monotonic()
        m.poll(2.0)
        stalled = [t for t, msg in m.messages if msg == "WATCHDOG=1" and t > stalled_from]
        assert stalled == [], "the watchdog was fed while the main loop was stopped"
        proc.send_signal(signal.SIGCONT)
        resumed_from = time.monotonic()
        m.poll(2.0)
        resumed = [t for t, msg in m.messages if msg == "WATCHDOG=1" and t > resumed_from]
        assert len(resumed) >= 1, "no watchdog ping after the loop resumed"
    finally:
        proc.send_signal(signal.SIGCONT)
        rc, _, err = _stop(proc)
        m.close()
        sink.close()
    assert rc == 0, err


def test_watchdog_pid_of_another_process_means_no_pings(tmp_path):
    m = Manager(tmp_path / "notify")
    sink = Sink()
    env = dict(os.environ, NOTIFY_SOCKET=m.env, WATCHDOG_USEC="200000", WATCHDOG_PID="1")
    proc = subprocess.Popen([str(binary("beamcald")), "--table", str(TABLES / "identity.bcal"), "--listen",
                             f"127.0.0.1:{free_port()}", "--forward", sink.addr], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert m.wait_for("READY=1", 15)
        m.poll(1.0)
    finally:
        rc, _, err = _stop(proc)
        m.close()
        sink.close()
    assert rc == 0, err
    assert not any(msg == "WATCHDOG=1" for _, msg in m.messages)


def test_bad_notify_socket_is_reported_and_the_daemon_still_runs(tmp_path):
    sink = Sink()
    env = dict(os.environ, NOTIFY_SOCKET="relative/path")
    proc = subprocess.Popen([str(binary("beamcald")), "--table", str(TABLES / "identity.bcal"), "--listen",
                             f"127.0.0.1:{free_port()}", "--forward", sink.addr, "--max-seconds", "0.5"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out, err = proc.communicate(timeout=20)
    sink.close()
    assert proc.returncode == 0, err
    assert "NOTIFY_SOCKET 'relative/path'" in err
