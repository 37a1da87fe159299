"""calibrate.py batch on a small local Dask cluster: outputs and per-file JSON, resumption,
failures reported per file, the state a killed worker leaves behind."""
import json

import pytest

from beamcal import pcap
from beamcal.cli import main
from beamcal.exports import ExportOptions
from beamcal.exports.batch import BatchError, run_batch
from conftest import VECTORS
from downstream_data import synthetic_drive

TABLE = VECTORS / "tables" / "factory_sztaki.bcal"


@pytest.fixture()
def drives(tmp_path):
    folder = tmp_path / "drives"
    (folder / "day2").mkdir(parents=True)
    for i, name in enumerate(["a", "b", "day2/c"]):
        synthetic_drive(folder / f"{name}.pcap", revolutions=1.2, seed=10 + i)
    (folder / "corrupt.pcap").write_bytes(b"\xd4\xc3\xb2\xa1" + bytes(range(256)) * 3)
    good = (VECTORS / "packets" / "single_all_lasers.bin").read_bytes()[:1206]
    pcap.write_pcap(folder / "other_sensor.pcap", [good] * 3, [0.0, 0.1, 0.2], dst_port=2370)
    (folder / "notes.txt").write_text("not a capture, not picked up\n")
    return folder


def by_name(report):
    return {r["source"].rsplit("/", 1)[-1]: r for r in report.results}


def test_batch_outputs_failures_and_resume(tmp_path, drives):
    out = tmp_path / "out"
    report = run_batch([drives], TABLE, "las", out, workers=1, processes=False)
    results = by_name(report)
    assert set(results) == {"a.pcap", "b.pcap", "c.pcap", "corrupt.pcap", "other_sensor.pcap"}
    assert {n for n, r in results.items() if r["status"] == "ok"} == {"a.pcap", "b.pcap", "c.pcap"}
    assert "no UDP datagrams to port 2368" in results["other_sensor.pcap"]["error"]
    assert "corrupt.pcap" in results["corrupt.pcap"]["error"]
    for stem in "abc":
        summary = json.loads((out / f"{stem}.json").read_text())
        assert (out / f"{stem}.las").is_file() and summary["output"] == f"{stem}.las"
        assert summary["table_id"] == "3fb35804" and summary["points"] > 100_000
        assert summary["time_span"]["duration_s"] > 0.1 and "no_return" in summary["drops"]
        assert summary["points"] + summary["drops"]["no_return"] == 384 * summary["packets"]
    assert not (out / "corrupt.json").exists()
    assert "FAILED" in report.table() and "3 exported" in report.table()
    # the same again: everything done is skipped, the failures are tried again
    again = by_name(run_batch([drives], TABLE, "las", out, workers=1, processes=False))
    assert [again[n]["status"] for n in ("a.pcap", "b.pcap", "c.pcap")] == ["skipped"] * 3
    assert again["corrupt.pcap"]["status"] == "failed"
    # other options: redone
    redo = by_name(run_batch([drives / "a.pcap"], TABLE, "las", out,
                             ExportOptions(cut_cdeg=9000), workers=1, processes=False))
    assert redo["a.pcap"]["status"] == "ok"
    assert json.loads((out / "a.json").read_text())["key"]["options"]["cut_cdeg"] == 9000


def test_files_exported_by_other_software_are_redone(tmp_path, drives, monkeypatch):
    """The resume key holds the software's digest: after an upgrade (or a rebuilt kernel) the
    finished files are exported again, not skipped."""
    from beamcal.exports import batch
    out = tmp_path / "out"
    run_batch([drives / "a.pcap"], TABLE, "pcd", out, workers=1, processes=False)
    recorded = json.loads((out / "a.json").read_text())["key"]["software"]
    assert recorded == batch.software_id() and len(recorded) == 16
    again = by_name(run_batch([drives / "a.pcap"], TABLE, "pcd", out, workers=1, processes=False))
    assert again["a.pcap"]["status"] == "skipped"
    monkeypatch.setattr(batch, "_SOFTWARE_ID", "0" * 16)
    upgraded = by_name(run_batch([drives / "a.pcap"], TABLE, "pcd", out, workers=1, processes=False))
    assert upgraded["a.pcap"]["status"] == "ok"
    assert json.loads((out / "a.json").read_text())["key"]["software"] == "0" * 16


def test_state_left_by_a_killed_worker_is_resumed(tmp_path, drives):
    out = tmp_path / "out"
    inputs = [drives / "a.pcap", drives / "b.pcap", drives / "day2" / "c.pcap"]
    run_batch(inputs, TABLE, "parquet", out, workers=1, processes=False)
    finished = (out / "a.parquet").stat().st_mtime_ns
    # b: killed while writing (only its staging directory exists);
    # c: killed between the output and its JSON
    (out / "b.parquet").unlink()
    (out / "b.json").unlink()
    (out / ".b.parquet.partial-12345").mkdir()
    (out / ".b.parquet.partial-12345" / "b.parquet").write_bytes(b"half")
    (out / "c.json").unlink()
    report = by_name(run_batch(inputs, TABLE, "parquet", out, workers=1, processes=False))
    assert report["a.pcap"]["status"] == "skipped"
    assert (out / "a.parquet").stat().st_mtime_ns == finished       # a finished file is kept
    assert report["b.pcap"]["status"] == report["c.pcap"]["status"] == "ok"
    assert not list(out.glob(".*"))
    import pyarrow.parquet as pq
    assert pq.read_metadata(out / "b.parquet").num_rows == report["b.pcap"]["points"]


def test_cli_batch_on_worker_processes(tmp_path, drives, capsys):
    out = tmp_path / "out"
    code = main(["batch", str(drives / "a.pcap"), str(drives / "b.pcap"), "--table", str(TABLE),
                 "--format", "pcd", "--out", str(out), "--workers", "2"])
    assert code == 0
    err = capsys.readouterr().err
    assert "2 exported" in err and "[2/2]" in err
    pids = {json.loads((out / f"{s}.json").read_text())["worker_pid"] for s in "ab"}
    import os
    assert os.getpid() not in pids                     # ran in worker processes
    code = main(["batch", str(drives), "--table", str(TABLE), "--format", "pcd", "--out", str(out),
                 "--threads", "--workers", "1"])
    assert code == 1                                    # two bad captures in the directory
    err = capsys.readouterr().err
    assert "FAILED" in err and "2 skipped" in err


def test_bad_batch_input_is_refused(tmp_path, drives, capsys):
    assert main(["batch", str(tmp_path / "nothing"), "--table", str(TABLE), "--format", "las",
                 "--out", str(tmp_path / "o")]) == 2
    assert "no such file or directory" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    with pytest.raises(BatchError, match="no capture files"):
        run_batch([tmp_path / "empty"], TABLE, "las", tmp_path / "o")
    corrupt = tmp_path / "bad.bcal"
    corrupt.write_bytes(TABLE.read_bytes()[:-1] + b"\0")
    assert main(["batch", str(drives), "--table", str(corrupt), "--format", "las",
                 "--out", str(tmp_path / "o")]) == 2
    assert "invalid calibration table" in capsys.readouterr().err
    clash = tmp_path / "clash"
    clash.mkdir()
    (clash / "a.pcap").write_bytes((drives / "a.pcap").read_bytes())
    with pytest.raises(BatchError, match="same output a"):
        run_batch([drives / "a.pcap", clash / "a.pcap"], TABLE, "las", tmp_path / "o")


def test_a_recomputed_finished_task_leaves_the_file_untouched(tmp_path, drives):
    """Dask recomputes a finished task whose result lived on a worker that died."""
    from beamcal.exports.batch import job_key, run_one
    out = tmp_path / "out"
    run_batch([drives / "a.pcap"], TABLE, "pcd", out, workers=1, processes=False)
    stamp = (out / "a.pcd").stat().st_mtime_ns, (out / "a.json").stat().st_mtime_ns
    key = json.loads((out / "a.json").read_text())["key"]
    assert key == job_key(drives / "a.pcap", "3fb35804", "pcd", ExportOptions())
    again = run_one(str(drives / "a.pcap"), TABLE.read_bytes(), "pcd", str(out),
                    ExportOptions().key(), key)
    assert again["status"] == "ok"
    assert ((out / "a.pcd").stat().st_mtime_ns, (out / "a.json").stat().st_mtime_ns) == stamp
    forced = by_name(run_batch([drives / "a.pcap"], TABLE, "pcd", out, workers=1,
                               processes=False, force=True))
    assert forced["a.pcap"]["status"] == "ok"
    assert (out / "a.json").stat().st_mtime_ns != stamp[1]


def test_existing_scheduler(tmp_path, drives, capsys):
    from dask.distributed import LocalCluster
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                      dashboard_address=None) as cluster:
        code = main(["batch", str(drives / "a.pcap"), "--table", str(TABLE), "--format", "mcap",
                     "--out", str(tmp_path / "out"), "--scheduler", cluster.scheduler_address])
    assert code == 0
    err = capsys.readouterr().err
    assert f"at {cluster.scheduler_address}" in err and "1 exported" in err
    assert (tmp_path / "out" / "a.mcap").is_file() and (tmp_path / "out" / "a.json").is_file()


def test_a_large_capture_in_pieces_equals_the_whole_export(tmp_path):
    """split_bytes below the capture size: one task per piece, joined by a merge task (laz: the
    pieces' compressed chunks under one chunk table); the file is the one-task export, point for
    point (scan numbers too), and the counts add up."""
    import laspy
    import numpy as np
    import pyarrow.parquet as pq
    from beamcal.exports import export_capture
    from beamcal.exports.batch import plan_pieces, run_piece
    capture = tmp_path / "long.pcap"
    # pieces shorter than a revolution: some own one scan, some none
    synthetic_drive(capture, revolutions=3.2, seed=21)
    split = capture.stat().st_size // 4 + 1
    assert len(plan_pieces(capture, split)) == 4
    for fmt in ("las", "laz", "parquet"):
        whole = export_capture(capture, TABLE, fmt, tmp_path / f"whole.{fmt}")
        out = tmp_path / f"out_{fmt}"
        report = run_batch([capture], TABLE, fmt, out, workers=2, processes=False,
                           split_bytes=split)
        result = by_name(report)["long.pcap"]
        assert result["status"] == "ok" and result["pieces"] == 4, result
        for name in ("packets", "points", "datagrams", "scans", "complete_scans", "frames"):
            assert result[name] == whole[name], name
        assert result["drops"] == whole["drops"]
        assert result["time_span"] == whole["time_span"]
        assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []   # pieces removed
        if fmt == "parquet":
            a, b = pq.read_table(tmp_path / "whole.parquet"), pq.read_table(out / "long.parquet")
            assert a.equals(b)
        else:
            a, b = laspy.read(tmp_path / f"whole.{fmt}"), laspy.read(out / f"long.{fmt}")
            assert a.header.point_count == b.header.point_count == whole["points"]
            assert np.array_equal(a.header.mins, b.header.mins)
            assert np.array_equal(a.header.maxs, b.header.maxs)
            assert np.array_equal(a.header.number_of_points_by_return,
                                  b.header.number_of_points_by_return)
            assert np.array_equal(a.points.array, b.points.array)
        if fmt == "las":
            again = by_name(run_batch([capture], TABLE, fmt, out, workers=1, processes=False,
                                      split_bytes=split))
            assert again["long.pcap"]["status"] == "skipped"
    # a finished piece is not redone (a killed batch resumes with the pieces still missing)
    options = ExportOptions().key()
    key = {"k": 1}
    piece_dir = tmp_path / "pieces"
    first = run_piece(str(capture), TABLE.read_bytes(), "las", str(piece_dir), options, key, 1,
                      300, 900)
    assert first["status"] == "ok" and first["packets"] == 600
    assert run_piece(str(capture), TABLE.read_bytes(), "las", str(piece_dir), options, key, 1,
                     300, 900) == first


def _bag_messages(path):
    from rosbags.rosbag2 import Reader
    with Reader(path) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()], \
            reader.message_count, reader.start_time, reader.end_time


def _mcap_messages(path):
    from mcap.reader import make_reader
    with open(path, "rb") as handle:
        reader = make_reader(handle)
        messages = [(ch.topic, m.log_time, m.publish_time, m.sequence, bytes(m.data))
                    for _, ch, m in reader.iter_messages()]
        stats = reader.get_summary().statistics
        metadata = [(r.name, r.metadata) for r in reader.iter_metadata()]
    return messages, stats, metadata


@pytest.mark.parametrize("fmt, organized", [("rosbag2", False), ("mcap", False), ("pcd", False),
                                            ("pcd", True)])
def test_ros_and_pcd_captures_in_pieces_equal_the_whole_export(tmp_path, fmt, organized):
    """rosbag2: one split bag of the pieces' sqlite3 files, mcap: the pieces' compressed chunks
    under one summary (sequence numbers continued), pcd: the capture's time origin and width
    applied by the merge; each gives the one-task export's messages / bytes."""
    from beamcal.exports import export_capture
    from beamcal.exports.batch import plan_pieces
    capture = tmp_path / "long.pcap"
    synthetic_drive(capture, revolutions=3.2, seed=21)
    split = capture.stat().st_size // 4 + 1
    assert len(plan_pieces(capture, split)) == 4
    options = ExportOptions(organized=organized)
    whole_out = tmp_path / ("whole" + {"rosbag2": ".rosbag2", "mcap": ".mcap", "pcd": ".pcd"}[fmt])
    whole = export_capture(capture, TABLE, fmt, whole_out, options)
    out = tmp_path / "out"
    result = by_name(run_batch([capture], TABLE, fmt, out, options, workers=2, processes=False,
                               split_bytes=split))["long.pcap"]
    assert result["status"] == "ok" and result["pieces"] == 4, result
    for name in ("packets", "points", "datagrams", "scans", "complete_scans", "frames"):
        assert result[name] == whole[name], name
    assert result["time_span"] == whole["time_span"]
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []
    merged = out / result["output"]
    if fmt == "rosbag2":
        a, b = _bag_messages(whole_out), _bag_messages(merged)
        assert a == b and a[1] == whole["scans"]
        assert len(list(merged.glob("*.db3"))) == 4          # a split bag: one file per piece
    elif fmt == "mcap":
        (a, sa, ma), (b, sb, mb) = _mcap_messages(whole_out), _mcap_messages(merged)
        assert a == b and [m[3] for m in b] == list(range(whole["scans"]))
        assert ma == mb
        assert (sa.message_count, sa.message_start_time, sa.message_end_time,
                sa.channel_message_counts) == (sb.message_count, sb.message_start_time,
                                               sb.message_end_time, sb.channel_message_counts)
    else:
        assert whole_out.read_bytes() == merged.read_bytes()
