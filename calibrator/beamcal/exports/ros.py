"""ROS 2: a rosbag2 directory (rosbags, sqlite3) and a single MCAP file (mcap, ROS 2 CDR with its
ros2msg schema, so Foxglove Studio shows the cloud), one sensor_msgs/PointCloud2 per revolution.

Header stamp: the scan's first firing; the bag's log time: its last firing (when a driver could
have published it). Frame id and topic from ExportOptions.
"""
from __future__ import annotations

import math

import numpy as np

from .cloud import FIELDS, cloud_records
from . import close_quietly

MSGTYPE = "sensor_msgs/msg/PointCloud2"


def typestore():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_HUMBLE)


def stamp_parts(t_s: float) -> tuple:
    """(sec, nanosec) of a time in seconds."""
    ns = int(round(t_s * 1e9))
    return ns // 1_000_000_000, ns % 1_000_000_000


class _CloudSerializer:
    def __init__(self, options):
        self.options = options
        self.store = typestore()
        t = self.store.types
        self.PointCloud2 = t["sensor_msgs/msg/PointCloud2"]
        self.PointField = t["sensor_msgs/msg/PointField"]
        self.Header = t["std_msgs/msg/Header"]
        self.Time = t["builtin_interfaces/msg/Time"]
        self.fields = [self.PointField(name=n, offset=o, datatype=d, count=1) for n, o, d in FIELDS]

    def message(self, scan) -> tuple:
        """(log time [ns], CDR bytes) of one scan."""
        records = cloud_records(scan, self.options.organized)
        height, width = (records.shape if records.ndim == 2 else (1, records.shape[0]))
        sec, nanosec = stamp_parts(scan.start_time_s)
        msg = self.PointCloud2(
            header=self.Header(stamp=self.Time(sec=sec, nanosec=nanosec),
                               frame_id=self.options.frame_id),
            height=height, width=width, fields=self.fields, is_bigendian=False,
            point_step=records.dtype.itemsize, row_step=records.dtype.itemsize * width,
            data=np.ascontiguousarray(records).reshape(-1).view(np.uint8),
            is_dense=not self.options.organized)
        log_ns = int(round(scan.end_time_s * 1e9)) if math.isfinite(scan.end_time_s) else 0
        return log_ns, self.store.serialize_cdr(msg, MSGTYPE)


class Rosbag2Writer:
    def __init__(self, path, options, meta):
        from rosbags.rosbag2 import Writer
        self.serializer = _CloudSerializer(options)
        self.writer = Writer(path, version=8)
        self.writer.open()
        self.connection = self.writer.add_connection(options.topic, MSGTYPE,
                                                     typestore=self.serializer.store)

    def write_scan(self, scan) -> None:
        log_ns, data = self.serializer.message(scan)
        self.writer.write(self.connection, log_ns, data)

    def close(self) -> None:
        self.writer.close()

    def abort(self) -> None:
        close_quietly(self.writer)


class McapWriter:
    def __init__(self, path, options, meta):
        from mcap.writer import Writer
        self.serializer = _CloudSerializer(options)
        self.handle = open(path, "wb")
        self.writer = Writer(self.handle)
        self.writer.start(profile="ros2", library="beamcal")
        schema_text = self.serializer.store.generate_msgdef(MSGTYPE, ros_version=2)[0]
        schema = self.writer.register_schema(name=MSGTYPE, encoding="ros2msg",
                                             data=schema_text.encode())
        self.channel = self.writer.register_channel(topic=options.topic, message_encoding="cdr",
                                                    schema_id=schema)
        self.writer.add_metadata("beamcal", {k: str(v) for k, v in meta.items()})
        self.sequence = 0

    def start_piece(self, scan_offset: int) -> None:
        """A piece of a capture: its messages' sequence numbers continue the pieces before it
        (scan_offset scans), so the merged file is the one-task export (batch.merge_mcap)."""
        self.sequence = int(scan_offset)

    def write_scan(self, scan) -> None:
        log_ns, data = self.serializer.message(scan)
        sec, nanosec = stamp_parts(scan.start_time_s)
        self.writer.add_message(channel_id=self.channel, log_time=log_ns, data=data,
                                publish_time=sec * 1_000_000_000 + nanosec, sequence=self.sequence)
        self.sequence += 1

    def close(self) -> None:
        self.writer.finish()
        self.handle.close()

    def abort(self) -> None:
        self.handle.close()
