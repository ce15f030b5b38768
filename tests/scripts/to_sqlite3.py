#!/usr/bin/env python3
"""Rewrites a rosbag2 bag in sqlite3 storage with PyPI rosbags (an independent writer): every
connection and message of SRC, the same bytes, into the new bag folder DST.

Usage: to_sqlite3.py SRC_BAG DST_BAG
"""
import sys
from pathlib import Path

from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore


def main():
    typestore = get_typestore(Stores.ROS2_HUMBLE)
    with Reader(Path(sys.argv[1])) as reader, Writer(Path(sys.argv[2]), version=9,
                                                     storage_plugin=StoragePlugin.SQLITE3) as writer:
        out = {}
        for c in reader.connections:
            out[c.id] = writer.add_connection(c.topic, c.msgtype, typestore=typestore)
        for c, t, raw in reader.messages():
            writer.write(out[c.id], t, raw)


if __name__ == "__main__":
    main()
