"""make package and the install test: the .deb built from the release build is installed into a
throwaway root (dpkg --root with --force-script-chrootless, so the maintainer scripts run with
DPKG_ROOT set, as Debian's bootstrap tools do; --force-depends since the throwaway root has no
libc6/libpcap entries of its own: the binaries run on the host's libraries), then:
the installed beamcald --check-config on the shipped default config and on an operator's
instance config, a short replay as the package's system user, an upgrade to a second build that
keeps the operator's edit of the conffile, remove and purge; systemd-analyze verify of the unit
and lintian where installed. systemd is not PID 1 here: the unit's start, readiness, watchdog
and hardening at run time are not exercised by this test (readiness and watchdog: test_systemd.py).
"""
import gzip
import json
import os
import pathlib
import shutil
import subprocess

import pytest

from conftest import VECTORS, beamcal_build

ROOT_DIR = pathlib.Path(__file__).resolve().parents[2]
BUILD_DEB = ROOT_DIR / "packaging" / "build-deb.sh"

pytestmark = pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("dpkg-deb"),
                                reason="the install test needs root (dpkg --root, setpriv) and dpkg-deb")


def _run(*cmd, check=True, **kw):
    p = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=120, **kw)
    if check and p.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, cmd))} -> {p.returncode}\n{p.stdout}\n{p.stderr}")
    return p


def _version():
    for line in (ROOT_DIR / "firmware/include/beamcal/bc_version.h").read_text().splitlines():
        if line.startswith("#define BC_VERSION_STRING"):
            return line.split('"')[1]
    raise AssertionError("no BC_VERSION_STRING")


@pytest.fixture(scope="module")
def debs(tmp_path_factory):
    build = beamcal_build()
    if not (build / "bin" / "beamcald").exists():
        pytest.fail(f"{build}/bin/beamcald missing: build first (make build)")
    out = tmp_path_factory.mktemp("dist")
    v1, v2 = _version(), _version() + "+upgrade1"
    deb1 = pathlib.Path(_run(BUILD_DEB, "--build", build, "--version", v1, "--out", out / "1").stdout.split()[-1])
    deb2 = pathlib.Path(_run(BUILD_DEB, "--build", build, "--version", v2, "--out", out / "2").stdout.split()[-1])
    arch = _run("dpkg", "--print-architecture").stdout.strip()
    assert deb1.name == f"beamcal_{v1}_{arch}.deb" and deb2.name == f"beamcal_{v2}_{arch}.deb"
    return deb1, deb2, v1, v2


def _throwaway_root(path: pathlib.Path) -> pathlib.Path:
    for d in ("var/lib/dpkg/info", "var/lib/dpkg/updates", "var/lib/dpkg/triggers", "etc", "usr/sbin"):
        (path / d).mkdir(parents=True, exist_ok=True)
    for f in ("var/lib/dpkg/status", "var/lib/dpkg/available"):
        (path / f).touch()
    (path / "etc/passwd").write_text("root:x:0:0:root:/root:/bin/sh\n")
    (path / "etc/group").write_text("root:x:0:\n")
    (path / "etc/shadow").write_text("root:*:19000:0:99999:7:::\n")
    (path / "etc/gshadow").write_text("root:*::\n")
    if pathlib.Path("/etc/login.defs").exists():
        shutil.copy("/etc/login.defs", path / "etc/login.defs")
    return path


def _dpkg(root, *args, check=True):
    env = dict(os.environ, PATH="/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin")
    return _run("dpkg", f"--root={root}", "--force-script-chrootless", "--force-depends", *args,
                check=check, env=env)


def _query(root, fmt):
    p = _run("dpkg-query", f"--admindir={root}/var/lib/dpkg", "-W", f"-f={fmt}", "beamcal", check=False)
    return p.stdout if p.returncode == 0 else None


def _user(root):
    for line in (root / "etc/passwd").read_text().splitlines():
        f = line.split(":")
        if f[0] == "beamcal":
            return int(f[2]), int(f[3]), f[5], f[6]
    return None


def test_lintian_and_contents(debs):
    deb1, _, v1, _ = debs
    files = _run("dpkg-deb", "-c", deb1).stdout
    for path in ("./usr/bin/beamcald", "./usr/bin/beamcal-correct", "./usr/bin/beamcal-replay",
                 "./usr/bin/beamcal-bench", "./usr/bin/beamcal-can-dump", "./lib/systemd/system/beamcald@.service",
                 "./etc/beamcal/default.conf", "./var/lib/beamcal/tables/", "./var/lib/beamcal/captures/",
                 "./usr/share/man/man1/beamcald.1.gz", "./usr/share/doc/beamcal/copyright"):
        assert path in files, path
    assert _run("dpkg-deb", "-f", deb1, "Version").stdout.strip() == v1
    depends = _run("dpkg-deb", "-f", deb1, "Depends").stdout
    assert "libc6" in depends and "libpcap" in depends, depends
    if shutil.which("lintian"):
        p = _run("lintian", "--allow-root", deb1, check=False)
        errors = [line for line in p.stdout.splitlines() if line.startswith("E:")]
        assert not errors, p.stdout


def test_unit_verifies(debs, tmp_path):
    if not shutil.which("systemd-analyze"):
        pytest.skip("no systemd-analyze")
    deb1 = debs[0]
    root = tmp_path / "verify"
    _run("dpkg-deb", "-x", deb1, root)
    (root / "bin").mkdir(exist_ok=True)
    shutil.copy("/bin/kill", root / "bin/kill")   # ExecReload's command must exist in the root
    for unit in pathlib.Path("/lib/systemd/system").glob("*.target"):
        shutil.copy(unit, root / "lib/systemd/system" / unit.name)
    p = _run("systemd-analyze", "verify", "--man=no", f"--root={root}", "beamcald@front.service", check=False)
    assert p.returncode == 0 and not p.stderr.strip(), p.stderr
    unit = (root / "lib/systemd/system/beamcald@.service").read_text()
    for line in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "ExecReload=/bin/kill -HUP $MAINPID",
                 "NoNewPrivileges=yes", "ProtectSystem=strict", "ProtectHome=yes", "PrivateTmp=yes",
                 "CapabilityBoundingSet=CAP_NET_ADMIN CAP_SYS_NICE CAP_IPC_LOCK", "ReadWritePaths=",
                 "User=beamcal", "ExecStart=/usr/bin/beamcald --config /etc/beamcal/%i.conf",
                 "SyslogLevelPrefix=yes", "CPUSchedulingPolicy=fifo"):
        assert line in unit, line


def test_unit_exposure(debs, tmp_path):
    """systemd's own review of the installed unit's sandboxing (systemd-analyze security, offline):
    the overall exposure stays at or below 3.0 ("OK"; 2.4 at 0.9.0, 9.6 for a unit without any
    hardening), so a hardening line lost from the unit fails here."""
    if not shutil.which("systemd-analyze") or \
            "--offline" not in _run("systemd-analyze", "security", "--help", check=False).stdout:
        pytest.skip("no systemd-analyze security --offline (systemd < 250)")
    root = tmp_path / "exposure"
    _run("dpkg-deb", "-x", debs[0], root)
    unit = root / "lib/systemd/system/beamcald@.service"
    p = _run("systemd-analyze", "security", "--offline=yes", "--threshold=30", unit, check=False)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr
    assert "Overall exposure level" in p.stdout, p.stdout[-500:]
    bare = tmp_path / "bare@.service"
    bare.write_text("[Service]\nExecStart=/usr/bin/beamcald\n")
    q = _run("systemd-analyze", "security", "--offline=yes", "--threshold=30", bare, check=False)
    assert q.returncode != 0, "the threshold must refuse a unit without hardening: " + q.stdout[-300:]


@pytest.fixture
def world_tmp():
    """A temporary directory the package user can traverse (pytest's are 0700 root)."""
    import tempfile
    path = pathlib.Path(tempfile.mkdtemp(prefix="beamcal-pkg-", dir="/tmp"))
    path.chmod(0o755)
    yield path
    shutil.rmtree(path, ignore_errors=True)


def test_install_run_upgrade_remove_purge(debs, world_tmp):
    deb1, deb2, v1, v2 = debs
    tmp_path = world_tmp
    root = _throwaway_root(tmp_path / "root")
    _dpkg(root, "-i", deb1)
    assert _query(root, "${Version} ${Status}") == f"{v1} install ok installed"
    assert "/etc/beamcal/default.conf" in _query(root, "${Conffiles}")
    user = _user(root)
    assert user, "postinst created no beamcal user"
    uid, gid, home, shell = user
    assert 0 < uid < 1000 and home == "/var/lib/beamcal" and shell == "/usr/sbin/nologin"
    st = (root / "var/lib/beamcal/captures").stat()
    assert (st.st_uid, st.st_gid) == (uid, gid)
    st = (root / "var/lib/beamcal/tables").stat()
    assert st.st_uid == 0 and not st.st_mode & 0o022   # the daemon reads tables, cannot replace them
    man = gzip.decompress((root / "usr/share/man/man1/beamcald.1.gz").read_bytes()).decode()
    assert man.startswith(".TH BEAMCALD 1") and "--config FILE" in man
    beamcald = root / "usr/bin/beamcald"

    # the shipped default: parses; its table (not shipped) is named with file, line and key
    p = _run(beamcald, "--config", root / "etc/beamcal/default.conf", "--check-config", check=False)
    assert p.returncode == 1 and "default.conf:" in p.stderr and "key 'table'" in p.stderr, p.stderr

    # an operator's instance: a table in tables/, the active one by symlink, a config from the default
    tables = root / "var/lib/beamcal/tables"
    shutil.copy(VECTORS / "tables" / "identity.bcal", tables / "front-2026-12-18.bcal")
    (tables / "front.bcal").symlink_to("front-2026-12-18.bcal")
    conf = (root / "etc/beamcal/default.conf").read_text()
    conf = conf.replace("/var/lib/beamcal/", f"{root}/var/lib/beamcal/")
    conf = conf.replace(f"{root}/var/lib/beamcal/tables/active.bcal", f"{tables}/front.bcal")
    conf = conf.replace("# out-pcap = ", "out-pcap = ")
    (root / "etc/beamcal/front.conf").write_text(conf)
    as_user = ["setpriv", f"--reuid={uid}", f"--regid={gid}", "--clear-groups", "--inh-caps=-all"]
    p = _run(*as_user, beamcald, "--config", root / "etc/beamcal/front.conf", "--check-config")
    assert "configuration OK" in p.stdout
    pcap_in = tmp_path / "in.pcap"
    shutil.copy(VECTORS / "packets" / "single_all_lasers.pcap", pcap_in)
    os.chmod(pcap_in, 0o644)
    p = _run(*as_user, beamcald, "--config", root / "etc/beamcal/front.conf", "--pcap", pcap_in, "--max",
             "--stats-interval", "0")
    final = json.loads(p.stdout.strip().splitlines()[-1])
    assert final["type"] == "final" and final["packets_in"] > 0 and final["points_out"] == final["points_in"]
    out = root / "var/lib/beamcal/captures/corrected.pcap"
    assert out.stat().st_uid == uid and final["pcap_written"] > 0
    # the package user cannot replace the active table
    p = _run(*as_user, "sh", "-c", f"echo x > {tables}/front.bcal.new", check=False)
    assert p.returncode != 0

    # upgrade to a second build: the operator's edit of the conffile is kept, nothing else touched
    with open(root / "etc/beamcal/default.conf", "a") as f:
        f.write("# edited by the operator\n")
    _dpkg(root, "-i", deb2)
    assert _query(root, "${Version} ${Status}") == f"{v2} install ok installed"
    assert "# edited by the operator" in (root / "etc/beamcal/default.conf").read_text()
    assert not list((root / "etc/beamcal").glob("*.dpkg-*"))
    assert (tables / "front.bcal").resolve().name == "front-2026-12-18.bcal"
    assert (root / "etc/beamcal/front.conf").read_text() == conf
    assert _user(root)[0] == uid   # the user is not created twice
    p = _run(*as_user, beamcald, "--config", root / "etc/beamcal/front.conf", "--check-config")

    # remove: programs gone, configuration kept
    _dpkg(root, "-r", "beamcal")
    assert not beamcald.exists() and not (root / "lib/systemd/system/beamcald@.service").exists()
    assert (root / "etc/beamcal/default.conf").exists()
    assert _query(root, "${Status}") == "deinstall ok config-files"
    # purge: conffile and state gone
    _dpkg(root, "-P", "beamcal")
    assert not (root / "etc/beamcal/default.conf").exists()
    assert not (root / "var/lib/beamcal").exists()
    assert _query(root, "${Status}") in (None, "", "unknown ok not-installed")
