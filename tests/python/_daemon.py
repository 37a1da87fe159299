"""Helpers of the daemon tests: start the real beamcald over loopback, a sink, expected points.

Everything binds 127.0.0.1 / ::1 with ephemeral ports; every wait is bounded in time.
"""
from __future__ import annotations

import csv
import json
import os
import pathlib
import select
import signal
import socket
import subprocess
import time

import numpy as np
import pytest

from beamcal import stream
from conftest import VECTORS, beamcal_build

PACKET_BYTES = 1206


def binary(name: str) -> pathlib.Path:
    path = beamcal_build() / "bin" / name
    if not path.exists():
        pytest.fail(f"{path} not found: run `make build` first (or set BEAMCAL_BUILD)")
    return path


def free_port(family=socket.AF_INET) -> int:
    with socket.socket(family, socket.SOCK_DGRAM) as s:
        s.bind(("::1" if family == socket.AF_INET6 else "127.0.0.1", 0))
        return s.getsockname()[1]


def packets(name: str) -> list:
    data = (VECTORS / "packets" / f"{name}.bin").read_bytes()
    return [data[i:i + PACKET_BYTES] for i in range(0, len(data), PACKET_BYTES)]


def expected_rows(case: str) -> dict:
    """packet index -> structured rows (block, laser, intensity, x, y, z) in wire order."""
    with open(VECTORS / "expected" / f"{case}.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    out: dict = {}
    for r in rows:
        out.setdefault(int(r["packet"]), []).append(
            (int(r["block"]), int(r["laser"]), int(r["intensity"]),
             float(r["x"]), float(r["y"]), float(r["z"])))
    return {k: np.array(v, dtype=[("block", "i4"), ("laser", "i4"), ("intensity", "i4"),
                                  ("x", "f8"), ("y", "f8"), ("z", "f8")]) for k, v in out.items()}


def table_id(path) -> int:
    from beamcal.table_io import table_id_of
    return table_id_of(pathlib.Path(path).read_bytes())


class Sink:
    """A UDP socket the daemon forwards to; collects decoded datagrams."""

    def __init__(self, family=socket.AF_INET):
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16 << 20)
        self.sock.bind(("::1" if family == socket.AF_INET6 else "127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.addr = f"[::1]:{self.port}" if family == socket.AF_INET6 else f"127.0.0.1:{self.port}"
        self.datagrams: list = []
        self.arrival: list = []

    def drain(self, quiet_s=0.3, limit_s=20.0):
        """Receive until nothing arrived for quiet_s (or limit_s in total)."""
        end = time.monotonic() + limit_s
        while time.monotonic() < end:
            ready, _, _ = select.select([self.sock], [], [], quiet_s)
            if not ready:
                return
            for _ in range(10000):
                try:
                    data = self.sock.recv(70000, socket.MSG_DONTWAIT)
                except BlockingIOError:
                    break
                self.datagrams.append(stream.decode_datagram(data))
                self.arrival.append(time.monotonic())

    def close(self):
        self.sock.close()


class Daemon:
    """A running beamcald; stop() returns (exit code, final stats dict, stderr text)."""

    def __init__(self, table, forward, *extra, listen=None, family=socket.AF_INET, wait=True):
        self.port = free_port(family)
        self.listen = listen or (f"[::1]:{self.port}" if family == socket.AF_INET6 else f"127.0.0.1:{self.port}")
        forwards = [forward] if isinstance(forward, str) else list(forward)
        cmd = [str(binary("beamcald")), "--table", str(table), "--listen", self.listen]
        for f in forwards:
            cmd += ["--forward", f]
        cmd += [str(e) for e in extra]
        self.stderr_path = pathlib.Path(os.environ.get("TMPDIR", "/tmp")) / f"beamcald-{os.getpid()}-{self.port}.log"
        self._stderr = open(self.stderr_path, "w+")
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self._stderr, text=True)
        if wait:
            self.wait_for("listening on", 10.0)
        self.send_sock = socket.socket(family, socket.SOCK_DGRAM)
        host = self.listen.rsplit(":", 1)[0].strip("[]")
        self.target = (host, int(self.listen.rsplit(":", 1)[1]))

    def stderr(self) -> str:
        return self.stderr_path.read_text()

    def wait_for(self, text, timeout_s):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if text in self.stderr():
                return
            if self.proc.poll() is not None:
                raise AssertionError(f"beamcald exited ({self.proc.returncode}): {self.stderr()}")
            time.sleep(0.02)
        raise AssertionError(f"beamcald: no '{text}' within {timeout_s} s: {self.stderr()}")

    def send(self, payloads, gap_s=0.0):
        for p in payloads:
            self.send_sock.sendto(p, self.target)
            if gap_s:
                time.sleep(gap_s)

    def send_signal(self, sig):
        self.proc.send_signal(sig)

    def stop(self, sig=signal.SIGTERM, timeout_s=10.0):
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            out, _ = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
            raise AssertionError("beamcald did not exit on the signal")
        self.send_sock.close()
        lines = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
        final = [s for s in lines if s.get("type") == "final"]
        text = self.stderr()
        self._stderr.close()
        self.stderr_path.unlink(missing_ok=True)
        return self.proc.returncode, (final[-1] if final else None), text, lines


def check_accounting(s: dict):
    """Counters that must always add up."""
    assert s["datagrams_in"] == s["packets_in"] + s["malformed_total"]
    assert s["malformed_total"] == sum(s["malformed"].values())
    assert s["points_out"] == s["points_in"]


def points_by_slot(dg) -> tuple:
    """(block, laser) of every point of a single-return datagram whose packets share one GPS time."""
    toff = dg.points["time_offset_100ns"].astype(np.int64)
    laser = dg.points["laser_id"].astype(np.int64)
    block = 2 * (toff % 2880 // 480) + laser // 32
    return block, laser


def slot_lut(rows) -> np.ndarray:
    """block * 64 + laser -> row index of the expected rows of one packet (-1: no return)."""
    lut = np.full(12 * 64, -1, dtype=np.int64)
    lut[rows["block"] * 64 + rows["laser"]] = np.arange(len(rows))
    return lut


def assert_matches(dg, rows, lut=None, tol_m=1e-4):
    """Every point of dg equals the expected row of the same (block, laser) for one packet."""
    lut = slot_lut(rows) if lut is None else lut
    block, laser = points_by_slot(dg)
    idx = lut[np.clip(block, 0, 11) * 64 + laser]
    assert (idx >= 0).all() and (block < 12).all(), "a point at a slot the reference has no return for"
    ref = rows[idx]
    for axis, name in (("x", "x_m"), ("y", "y_m"), ("z", "z_m")):
        err = np.abs(dg.points[name].astype(np.float64) - ref[axis])
        assert err.max() <= tol_m, f"{name} off by {err.max()} m (table {dg.table_id:08x})"
    assert (dg.points["intensity"] == ref["intensity"]).all()
