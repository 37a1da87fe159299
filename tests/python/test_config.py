"""beamcald --config FILE and --check-config: every option as a key, flags override the file,
each kind of error refused at start naming the file, the line and the key."""
import os
import pathlib
import subprocess

import pytest

from _daemon import Daemon, Sink, VECTORS, binary, packets, table_id

TABLES = VECTORS / "tables"


def _run(*args, timeout=15):
    return subprocess.run([str(binary("beamcald")), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def _write(path, *lines):
    path.write_text("\n".join(lines) + "\n")
    return path


def test_check_config_accepts_a_valid_file(tmp_path):
    conf = _write(tmp_path / "front.conf", "# the front sensor", "",
                  f"table = {TABLES / 'identity.bcal'}", "listen = 127.0.0.1:2368", "source = 192.0.2.7",
                  "forward = 127.0.0.1:2369", "forward = \"239.1.2.3:2369\"", "stats-interval = 10",
                  "datagram-bytes = 65507", "gro = true", "no-gso = false", "watch-table = yes",
                  "batch = 32", "hold-us = 0", "rcvbuf = 8388608", "can-interval = 1",
                  "can = unix:/run/nonexistent", "kernel-path = generic")
    p = _run("--config", conf, "--check-config")
    assert p.returncode == 0, p.stderr
    assert f"configuration OK in {conf}" in p.stdout
    assert f"id {table_id(TABLES / 'identity.bcal'):08x}" in p.stdout
    assert "from 192.0.2.7:0" in p.stdout and "2 forward destination(s)" in p.stdout


@pytest.mark.parametrize("lines,line_no,key,text", [
    (["lissten = 127.0.0.1:2368"], 3, "lissten", "unknown key 'lissten'"),
    (["batch = 1000"], 3, "batch", "bad value '1000': must be 1..256"),
    (["listen = nowhere"], 3, "listen", "bad value 'nowhere'"),
    (["stats-interval = -1"], 3, "stats-interval", "bad value '-1'"),
    (["gro = maybe"], 3, "gro", "bad value 'maybe': expected true or false"),
    (["kernel-path = sse9"], 3, "kernel-path", "bad value 'sse9'"),
    (["source = 300.1.2.3"], 3, "source", "bad value '300.1.2.3'"),
    (["# comment", "batch ="], 4, "batch", "has no value"),
    (["config = other.conf"], 3, "config", "command-line option only"),
])
def test_bad_key_or_value_names_file_line_and_key(tmp_path, lines, line_no, key, text):
    conf = _write(tmp_path / "bad.conf", f"table = {TABLES / 'identity.bcal'}", "forward = 127.0.0.1:9", *lines)
    for extra in ([], ["--check-config"]):
        p = _run("--config", conf, *extra)
        assert p.returncode == 2, p.stderr
        assert f"{conf}:{line_no}:" in p.stderr and f"'{key}'" in p.stderr, p.stderr
        assert text in p.stderr, p.stderr


def test_a_line_without_equals_is_refused(tmp_path):
    conf = _write(tmp_path / "bad.conf", "table /x.bcal")
    p = _run("--config", conf, "--check-config")
    assert p.returncode == 2 and f"{conf}:1: expected 'key = value'" in p.stderr


@pytest.mark.parametrize("case", ["missing", "directory", "corrupt"])
def test_unusable_table_names_file_line_and_key(tmp_path, case):
    table = {"missing": tmp_path / "nonexistent.bcal", "directory": tmp_path,
             "corrupt": tmp_path / "corrupt.bcal"}[case]
    if case == "corrupt":
        data = bytearray((TABLES / "identity.bcal").read_bytes())
        data[100] ^= 0xFF
        table.write_bytes(bytes(data))
    conf = _write(tmp_path / "t.conf", "forward = 127.0.0.1:9", f"table = {table}")
    for extra in ([], ["--check-config"]):
        p = _run("--config", conf, "--listen", "127.0.0.1:0", *extra)
        assert p.returncode == 1, p.stderr
        assert f"{conf}:2: key 'table'" in p.stderr and str(table) in p.stderr, p.stderr
        assert {"missing": "No such file", "directory": "Is a directory", "corrupt": "refused"}[case] in p.stderr


def test_unreadable_config_file_is_named(tmp_path):
    for path, why in ((tmp_path / "nonexistent.conf", "No such file"), (tmp_path, "Is a directory")):
        p = _run("--config", path, "--check-config")
        assert p.returncode == 2
        assert f"--config {path}: cannot" in p.stderr and why in p.stderr, p.stderr
    binary_file = tmp_path / "binary.conf"
    binary_file.write_bytes(b"table = x\0\n")
    p = _run("--config", binary_file)
    assert p.returncode == 2 and "NUL" in p.stderr
    big = tmp_path / "big.conf"
    big.write_text("# " + "x" * 70000 + "\n")
    p = _run("--config", big)
    assert p.returncode == 2 and "larger than" in p.stderr


def test_missing_required_keys_are_named(tmp_path):
    p = _run("--config", _write(tmp_path / "empty.conf", "# nothing"), "--check-config")
    assert p.returncode == 2 and "key 'table'" in p.stderr


def test_command_line_overrides_the_file(tmp_path):
    """The file says identity and forwards to a closed port; the command line gives another table
    and the real sink: the daemon runs with the command line's values."""
    sink = Sink()
    conf = _write(tmp_path / "d.conf", f"table = {TABLES / 'identity.bcal'}", "forward = 127.0.0.1:9",
                  "stats-interval = 0")
    d = Daemon(TABLES / "perturbed_eq1.bcal", sink.addr, "--config", conf)
    d.send(packets("single_all_lasers"))
    sink.drain()
    rc, stats, err, _ = d.stop()
    sink.close()
    assert rc == 0, err
    assert stats["table_id_u32"] == table_id(TABLES / "perturbed_eq1.bcal")
    assert stats["points_sent"] == stats["points_out"] > 0       # one destination: the sink, not :9
    assert {dg.table_id for dg in sink.datagrams} == {stats["table_id_u32"]}


def test_the_daemon_runs_from_the_file_alone(tmp_path):
    sink = Sink()
    port_file_listen = "127.0.0.1:0"
    conf = _write(tmp_path / "d.conf", f"table = {TABLES / 'identity.bcal'}", f"forward = {sink.addr}",
                  f"pcap = {VECTORS / 'packets' / 'single_all_lasers.pcap'}", "max = true")
    p = _run("--config", conf, "--listen", port_file_listen, timeout=30)
    assert p.returncode == 0, p.stderr
    sink.drain()
    sink.close()
    final = [line for line in p.stdout.splitlines() if '"type":"final"' in line]
    assert final and '"packets_in":0' not in final[-1]
    assert f"starting with --config {conf}" in p.stderr


@pytest.mark.parametrize("line,key,text", [
    ("source = 0.0.0.0", "source", "the unspecified address"),
    ("source = 239.1.2.3", "source", "a multicast group"),
    ("source = [::]", "source", "the unspecified address"),
    ("can = can/0", "can", "not an interface name"),
    ("can = averyveryverylongcanname", "can", "not an interface name"),
    ("can = unix:relative/path", "can", "absolute PATH"),
])
def test_source_and_can_syntax_is_checked_at_start_naming_file_line_and_key(tmp_path, line, key, text):
    conf = _write(tmp_path / "bad.conf", f"table = {TABLES / 'identity.bcal'}", "forward = 127.0.0.1:9", line)
    for extra in ([], ["--check-config"]):
        p = _run("--config", conf, *extra)
        assert p.returncode == 2, p.stderr
        assert f"{conf}:3: key '{key}'" in p.stderr and text in p.stderr, p.stderr


@pytest.mark.parametrize("line,key,text", [
    ("listen = 192.0.2.99:2368", "listen", "not an address of this host"),   # TEST-NET-1: never local
    ("can = beamcalnone9", "can", "CAN interface 'beamcalnone9'"),
    ("pcap = /nonexistent/drive.pcap", "pcap", "No such file"),
    ("out-pcap = /nonexistent/out.pcap", "out-pcap", "directory /nonexistent"),
])
def test_check_config_checks_this_host_naming_file_line_and_key(tmp_path, line, key, text):
    conf = _write(tmp_path / "host.conf", f"table = {TABLES / 'identity.bcal'}", "forward = 127.0.0.1:9", line)
    p = _run("--config", conf, "--check-config")
    assert p.returncode == 2, p.stderr
    assert f"{conf}:3: key '{key}'" in p.stderr and text in p.stderr, p.stderr
    assert "configuration OK" not in p.stdout
    if key == "pcap":
        return  # a capture is the input: no listen address to check
    p = _run("--config", conf, "--listen", "192.0.2.99:2368", "--check-config")  # the command line is named as such
    assert p.returncode == 2 and "--listen: cannot bind 192.0.2.99:2368" in p.stderr, p.stderr


def test_check_config_only_notes_a_port_in_use(tmp_path):
    """The running instance of the same configuration holds the port: checking a new table must pass."""
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as held:
        held.bind(("127.0.0.1", 0))
        port = held.getsockname()[1]
        conf = _write(tmp_path / "busy.conf", f"table = {TABLES / 'identity.bcal'}", "forward = 127.0.0.1:9",
                      f"listen = 127.0.0.1:{port}")
        p = _run("--config", conf, "--check-config")
    assert p.returncode == 0, p.stderr
    assert f"{conf}:3: key 'listen': port of 127.0.0.1:{port} in use now" in p.stderr
    assert "configuration OK" in p.stdout


@pytest.mark.skipif(os.geteuid() != 0, reason="--check-as takes another user's identity: needs root")
def test_check_as_names_what_the_service_user_cannot_open(tmp_path):
    """Run as root, --check-config reads everything; --check-as USER checks the files the daemon
    opens with USER's identity (nobody here) and names the key of each one USER cannot open."""
    import shutil
    import tempfile
    public = pathlib.Path(tempfile.mkdtemp(prefix="beamcal-check-as-", dir="/tmp"))
    try:
        public.chmod(0o755)
        table = public / "front.bcal"
        shutil.copy(TABLES / "identity.bcal", table)
        table.chmod(0o644)
        conf = _write(public / "front.conf", f"table = {table}", "forward = 127.0.0.1:9",
                      f"out-pcap = {public}/out.pcap")
        conf.chmod(0o644)
        p = _run("--config", conf, "--check-config", "--check-as", "nobody")
        assert p.returncode == 2, p.stderr       # root's directory: nobody cannot write the capture
        assert f"{conf}:3: key 'out-pcap': user nobody cannot write into the directory" in p.stderr, p.stderr
        assert "configuration OK" not in p.stdout
        public.chmod(0o777)
        p = _run("--config", conf, "--check-config", "--check-as", "nobody")
        assert p.returncode == 0, p.stderr
        assert "files checked as user nobody" in p.stderr and "configuration OK" in p.stdout
        table.chmod(0o600)                        # readable by root only
        p = _run("--config", conf, "--check-config")
        assert p.returncode == 0, p.stderr       # root alone sees no problem ...
        p = _run("--config", conf, "--check-config", "--check-as", "nobody")
        assert p.returncode == 2                  # ... the service user would not start
        assert f"{conf}:1: key 'table': user nobody cannot read the table: Permission denied" in p.stderr, p.stderr
    finally:
        shutil.rmtree(public, ignore_errors=True)


def test_check_as_needs_check_config_and_a_user(tmp_path):
    args = ["--table", TABLES / "identity.bcal", "--forward", "127.0.0.1:9"]
    p = _run(*args, "--check-as", "nobody")
    assert p.returncode == 2 and "--check-as only applies with --check-config" in p.stderr
    p = _run(*args, "--check-config", "--check-as", "beamcal-no-such-user")
    assert p.returncode == 2 and "--check-as beamcal-no-such-user: no such user" in p.stderr
    conf = _write(tmp_path / "as.conf", f"table = {TABLES / 'identity.bcal'}", "forward = 127.0.0.1:9",
                  "check-as = nobody")
    p = _run("--config", conf, "--check-config")
    assert p.returncode == 2 and f"{conf}:3: key 'check-as' is a command-line option only" in p.stderr
