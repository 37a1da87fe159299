"""calibrate.py export: every format read back with its own library agrees point for point with
beamcal-correct --csv (the same printed values); PointCloud2 fields, padding and stamps; LAS
scales, GpsTime, return numbers; atomic output and clear errors."""
import io
import json
import subprocess

import numpy as np
import pytest

from beamcal import fast
from beamcal.cli import main
from conftest import VECTORS, beamcal_build
from downstream_data import synthetic_drive

TABLE = VECTORS / "tables" / "perturbed_eq1.bcal"      # eq1, laser 17 disabled
HOUR = 1_700_000_000 - 1_700_000_000 % 3600


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    path = tmp_path_factory.mktemp("export") / "drive.pcap"
    synthetic_drive(path, revolutions=1.6, start_cdeg=30000, gps_start_us=3_599_950_000, seed=5)
    return path


@pytest.fixture(scope="module")
def reference(drive):
    """beamcal-correct's CSV rows: ints (packet, block, laser, azimuth, range, intensity), text."""
    binary = beamcal_build() / "bin" / "beamcal-correct"
    result = subprocess.run([str(binary), "--table", str(TABLE), str(drive), "--csv", "-"],
                            capture_output=True, text=True, timeout=120, check=True)
    lines = result.stdout.splitlines()[1:]
    ints = np.loadtxt(io.StringIO("\n".join(lines)), delimiter=",", usecols=range(6), dtype=np.int64)
    xyz_text = np.array([line.split(",", 6)[6] for line in lines])
    return ints, xyz_text


def xyz_text(x, y, z):
    return np.array([f"{a:.9f},{b:.9f},{c:.9f}" for a, b, c in
                     zip(np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(z, np.float64))])


def same_multiset(exported_keys, reference_keys):
    assert len(exported_keys) == len(reference_keys)
    assert np.array_equal(np.sort(exported_keys), np.sort(reference_keys))


def export(tmp_path, drive, fmt, *extra, name=None):
    out = tmp_path / (name or f"out.{fmt}")
    summary = tmp_path / f"{out.name}.json"
    code = main(["export", str(drive), "--table", str(TABLE), "--format", fmt, "--out", str(out),
                 "--quiet", "--summary-json", str(summary), *extra])
    assert code == 0
    assert not list(tmp_path.glob(".*partial*")), "staging directory left behind"
    return out, json.loads(summary.read_text())


def ring_of(laser):
    return fast.Corrector(TABLE).ring_of_laser[laser]


def read_bag_clouds(path):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_HUMBLE)
    with Reader(path) as reader:
        assert [c.msgtype for c in reader.connections] == ["sensor_msgs/msg/PointCloud2"]
        return [(connection.topic, t, raw, store.deserialize_cdr(raw, connection.msgtype))
                for connection, t, raw in reader.messages()]


CLOUD = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                  "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                  "offsets": [0, 4, 8, 16, 20, 24], "itemsize": 32})


def test_rosbag2_pointcloud2_fields_padding_stamps_and_points(tmp_path, drive, reference):
    out, summary = export(tmp_path, drive, "rosbag2", "--frame-id", "lidar_top")
    messages = read_bag_clouds(out)
    assert len(messages) == summary["scans"] == 3      # 60° + one revolution + 156°
    points = []
    last_stamp = 0
    for topic, log_ns, raw, msg in messages:
        assert topic == "/velodyne_points" and msg.header.frame_id == "lidar_top"
        assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
            ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 16, 7, 1),
            ("ring", 20, 4, 1), ("time", 24, 7, 1)]
        assert msg.point_step == 32 and msg.row_step == 32 * msg.width and msg.height == 1
        assert msg.is_dense and not msg.is_bigendian
        data = np.asarray(msg.data, np.uint8).reshape(-1, 32)
        assert not data[:, 12:16].any() and not data[:, 22:24].any() and not data[:, 28:32].any()
        cloud = data.reshape(-1).view(CLOUD)
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        assert HOUR + 3599 < stamp < HOUR + 3601 and stamp > last_stamp
        last_stamp = stamp
        assert cloud["time"].min() == 0 and cloud["time"].max() < 0.1001
        assert log_ns / 1e9 >= stamp
        points.append(cloud)
    cloud = np.concatenate(points)
    ints, text = reference
    keys = np.char.add(np.char.add(xyz_text(cloud["x"], cloud["y"], cloud["z"]), ","),
                       np.char.add(cloud["intensity"].astype(int).astype(str), ","))
    keys = np.char.add(keys, cloud["ring"].astype(str))
    ref = np.char.add(np.char.add(text, ","), ints[:, 5].astype(str))
    ref = np.char.add(np.char.add(ref, ","), ring_of(ints[:, 2]).astype(str))
    same_multiset(keys, ref)
    assert summary["points"] == len(ints) and summary["table_id"] == "bf256259"
    assert summary["drops"]["disabled_laser"] > 0


def test_rosbag2_across_the_top_of_the_hour_and_organized(tmp_path, drive):
    out, summary = export(tmp_path, drive, "rosbag2", "--organized", name="organized")
    messages = read_bag_clouds(out)
    stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for _, _, _, m in messages]
    assert stamps[0] < HOUR + 3600 < stamps[-1] + 0.1      # the drive crosses the hour
    for _, _, _, msg in messages:
        assert msg.height == 64 and not msg.is_dense and msg.row_step == 32 * msg.width
        cloud = np.asarray(msg.data, np.uint8).view(CLOUD).reshape(64, msg.width)
        assert np.array_equal(cloud["ring"][:, 0], np.arange(63, -1, -1))
        empty = np.isnan(cloud["x"])
        assert empty.any() and np.array_equal(empty, np.isnan(cloud["time"]))


def test_mcap_matches_the_bag(tmp_path, drive):
    from mcap.reader import make_reader
    bag, _ = export(tmp_path, drive, "rosbag2", name="bag")
    out, summary = export(tmp_path, drive, "mcap")
    with open(out, "rb") as handle:
        reader = make_reader(handle)
        schema_encodings = {s.encoding for s in reader.get_summary().schemas.values()}
        messages = [(channel.topic, channel.message_encoding, message.log_time, message.data)
                    for _, channel, message in reader.iter_messages()]
    assert schema_encodings == {"ros2msg"}
    bag_messages = read_bag_clouds(bag)
    assert len(messages) == len(bag_messages) == summary["scans"]
    for (topic, encoding, log_ns, data), (btopic, blog, braw, _) in zip(messages, bag_messages):
        assert encoding == "cdr" and topic == btopic and log_ns == blog and bytes(data) == bytes(braw)


@pytest.mark.parametrize("fmt", ["las", "laz"])
def test_las_and_laz(tmp_path, drive, reference, fmt):
    import laspy
    from beamcal.exports.las import unix_of_adjusted_gps_s
    out, summary = export(tmp_path, drive, fmt, "--file-source-id", "7")
    las = laspy.read(out)
    assert str(las.header.version) == "1.4" and las.header.point_format.id == 6
    assert np.all(las.header.scales <= 0.001) and np.all(las.header.scales * 0.5 <= 0.0005)
    assert las.header.file_source_id == 7 and las.header.global_encoding.gps_time_type == 1
    assert las.header.global_encoding.wkt
    assert len(las.points) == summary["points"]
    ints, text = reference
    # the CSV prints the float32 coordinates to 1e-9 m: back to those float32 first, which the
    # exporter rounds (else a value within 1e-9 of a half 0.1 mm step rounds the other way)
    xyz_ref = np.array([t.split(",") for t in text], np.float64).astype(np.float32).astype(np.float64)
    # quantisation ≤ 0.5 mm (here 0.05 mm), point for point as a multiset of integers
    ref_int = np.rint(xyz_ref / las.header.scales).astype(np.int64)
    keys = np.stack([las.X, las.Y, las.Z, las.intensity, las.user_data], axis=1).astype(np.int64)
    ref_keys = np.concatenate([ref_int, ints[:, [5, 2]]], axis=1)
    view = lambda a: np.ascontiguousarray(a).view([("", a.dtype)] * a.shape[1]).ravel()  # noqa: E731
    same_multiset(view(keys), view(ref_keys))
    assert np.max(np.abs(np.stack([las.x, las.y, las.z], 1)[:1000] - np.asarray(las.xyz)[:1000])) == 0
    assert np.all(las.return_number == 1) and np.all(las.number_of_returns == 1)
    assert set(np.unique(las.point_source_id)) == {0, 1, 2}
    assert np.array_equal(las.ring, ring_of(las.user_data))
    unix = unix_of_adjusted_gps_s(np.asarray(las.gps_time))
    assert HOUR + 3599.95 - 1e-6 <= unix.min() and unix.max() < HOUR + 3600.2
    assert unix.min() == pytest.approx(HOUR + 3599.95, abs=2e-6)


def test_las_dual_return_numbers(tmp_path):
    import laspy
    out = tmp_path / "dual.las"
    assert main(["export", str(VECTORS / "packets" / "dual_return.pcap"), "--table",
                 str(VECTORS / "tables" / "identity.bcal"), "--format", "las", "--out", str(out),
                 "--quiet"]) == 0
    las = laspy.read(out)
    assert set(np.unique(las.number_of_returns)) == {1, 2}
    two = las.number_of_returns == 2
    assert np.sum(two & (las.return_number == 1)) == np.sum(two & (las.return_number == 2)) > 0


def test_pcd_binary(tmp_path, drive, reference):
    from beamcal.exports.pcd import read_pcd
    out, summary = export(tmp_path, drive, "pcd")
    header = out.read_bytes()[:400].decode("ascii", "replace")
    assert "FIELDS x y z intensity ring time" in header and "DATA binary" in header
    cloud = read_pcd(out)
    ints, text = reference
    keys = np.char.add(np.char.add(xyz_text(cloud["x"], cloud["y"], cloud["z"]), ","),
                       cloud["intensity"].astype(int).astype(str))
    same_multiset(keys, np.char.add(np.char.add(text, ","), ints[:, 5].astype(str)))
    assert cloud["time"].min() == 0 and cloud["time"].max() < 0.17


def test_parquet_keyed_by_packet_block_laser(tmp_path, drive, reference):
    import pyarrow.parquet as pq
    out, summary = export(tmp_path, drive, "parquet")
    table = pq.read_table(out)
    assert table.schema.metadata[b"beamcal.table_id"] == b"bf256259"
    cols = {name: table.column(name).to_numpy() for name in table.column_names}
    order = np.lexsort((cols["laser"], cols["block"], cols["packet"]))
    ints, text = reference
    mine = np.stack([cols[n][order].astype(np.int64) for n in
                     ("packet", "block", "laser", "azimuth_cdeg", "range_raw", "intensity")], axis=1)
    assert np.array_equal(mine, ints)        # beamcal-correct writes wire order
    assert np.array_equal(xyz_text(cols["x_m"][order], cols["y_m"][order], cols["z_m"][order]), text)
    assert cols["x_m"].dtype == np.float32 and cols["time_s"].dtype == np.float64
    assert np.all(cols["scan_time_s"] >= 0)


def test_bad_inputs_exit_nonzero_with_the_reason(tmp_path, drive, capsys):
    text = tmp_path / "notes.pcap"
    text.write_text("not a capture\n" * 20)
    out = tmp_path / "x.las"
    assert main(["export", str(text), "--table", str(TABLE), "--format", "las", "--out", str(out),
                 "--quiet"]) == 2
    assert str(text) in capsys.readouterr().err and not out.exists()
    from beamcal import pcap
    other = tmp_path / "other.pcap"
    good = (VECTORS / "packets" / "single_all_lasers.bin").read_bytes()[:1206]
    pcap.write_pcap(other, [good] * 3, [0.0, 0.1, 0.2], dst_port=2370)
    assert main(["export", str(other), "--table", str(TABLE), "--format", "pcd", "--out", str(out),
                 "--quiet"]) == 2
    assert "no UDP datagrams to port 2368" in capsys.readouterr().err and not out.exists()
    assert not list(tmp_path.glob(".*partial*"))
    bad = VECTORS / "tables" / "identity.bcal"
    corrupt = tmp_path / "corrupt.bcal"
    corrupt.write_bytes(bad.read_bytes()[:-2] + b"\0\0")
    assert main(["export", str(drive), "--table", str(corrupt), "--format", "las", "--out",
                 str(out), "--quiet"]) == 2
    assert "invalid calibration table" in capsys.readouterr().err


def test_pcd_organized_and_progress(tmp_path, drive, capsys):
    from beamcal.exports.pcd import read_pcd
    out = tmp_path / "organized.pcd"
    assert main(["export", str(drive), "--table", str(TABLE), "--format", "pcd", "--out", str(out),
                 "--organized"]) == 0
    err = capsys.readouterr().err
    assert "export drive.pcap → pcd" in err and "100.0%" in err      # the progress line
    cloud = read_pcd(out)
    assert cloud.ndim == 2 and cloud.shape[0] == 64 * 3            # three revolutions stacked
    empty = np.isnan(cloud["x"])
    assert empty.any() and np.array_equal(empty, np.isnan(cloud["time"]))
    assert np.array_equal(cloud["ring"][:64, 0], np.arange(63, -1, -1))


PDAL_MISSING = ("PDAL is not installed: Debian 12 (bookworm), this machine's release, has no pdal "
                "or python3-pdal package, and PyPI's pdal is a source package that needs the "
                "PDAL C++ library installed")


def read_with_pdal(path):
    """(X, Y, Z integers at 0.1 mm, intensity, user data, GpsTime, return number, point source
    id) as PDAL reads them: the Python binding if it imports, else the pdal command."""
    import shutil
    dims = ["X", "Y", "Z", "Intensity", "UserData", "GpsTime", "ReturnNumber", "PointSourceId"]
    try:
        import pdal
    except ImportError:
        pdal = None
    if pdal is not None:
        pipeline = pdal.Reader.las(filename=str(path)).pipeline()
        pipeline.execute()
        array = pipeline.arrays[0]
        columns = [np.asarray(array[d], np.float64) for d in dims]
    elif shutil.which("pdal"):
        text = path.with_suffix(".pdal.csv")
        subprocess.run(["pdal", "translate", str(path), str(text),
                        "--writers.text.order=" + ",".join(dims),
                        "--writers.text.keep_unspecified=false",
                        "--writers.text.precision=6"], check=True, timeout=120)
        table = np.loadtxt(text, delimiter=",", skiprows=1, ndmin=2)
        columns = [table[:, i] for i in range(len(dims))]
    else:
        pytest.skip(PDAL_MISSING)
    columns[:3] = [np.rint(c / 1e-4).astype(np.int64) for c in columns[:3]]
    return columns


@pytest.mark.parametrize("fmt", ["las", "laz"])
def test_pdal_reads_the_las_and_laz_back(tmp_path, drive, fmt):
    """PDAL (where it installs) reads the same points as laspy, in file order."""
    import laspy
    out, summary = export(tmp_path, drive, fmt)
    x, y, z, intensity, user_data, gps_time, number, source = read_with_pdal(out)
    las = laspy.read(out)
    assert len(x) == len(las.points) == summary["points"]
    for got, want in ((x, las.X), (y, las.Y), (z, las.Z), (intensity, las.intensity),
                      (user_data, las.user_data), (number, las.return_number),
                      (source, las.point_source_id)):
        assert np.array_equal(got, np.asarray(want, np.int64))
    assert np.allclose(gps_time, np.asarray(las.gps_time), rtol=0, atol=2e-6)


def test_rounded_azimuth_export(tmp_path, drive):
    """--azimuth rounded: the points of Corrector(azimuth="rounded") (beamcal-correct --azimuth
    rounded, test_fast), not the default ones."""
    import pyarrow.parquet as pq
    out, summary = export(tmp_path, drive, "parquet", "--azimuth", "rounded")
    assert summary["options"]["azimuth"] == "rounded"
    table = pq.read_table(out).sort_by([("packet", "ascending")])
    rounded = fast.Corrector(TABLE, azimuth="rounded").correct_pcap(drive)
    default = fast.Corrector(TABLE).correct_pcap(drive)
    key = lambda x, y, z: np.sort(np.stack([x, y, z], 1).view("V12").ravel())  # noqa: E731
    got = key(*(table.column(c).to_numpy() for c in ("x_m", "y_m", "z_m")))
    assert np.array_equal(got, key(rounded.x_m, rounded.y_m, rounded.z_m))
    assert not np.array_equal(got, key(default.x_m, default.y_m, default.z_m))
