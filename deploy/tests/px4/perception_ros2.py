#!/usr/bin/env python3
"""perception.py's ROS 2 side against Cyclone DDS publishers and readers of its own: frames from a
sensor_msgs/Image topic (every encoding; a malformed frame refused), camera poses from PX4's
odometry at a frame's time (interpolated, with the mount), the grid published as a 32FC1 image.
Prints JSON for the Rust test (which checks the poses against cfmpc's own frame conversion).

Usage: perception_ros2.py PATH/TO/perception.py
"""
import importlib.util
import json
import struct
import sys
import time

import numpy as np
from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic


def load(path):
    spec = importlib.util.spec_from_file_location("perception", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main():
    per = load(sys.argv[1])
    ros = per.Ros2()
    ty = ros.types
    peer = DomainParticipant(ros.participant.domain_id if hasattr(ros.participant, "domain_id") else 0)
    reliable = Qos(Policy.Reliability.Reliable(10**9), Policy.Durability.Volatile, Policy.History.KeepLast(100))
    out = {}

    # Odometry first: the pose reader must hold samples before the frames need them.
    odom_w = DataWriter(peer, Topic(peer, "rt/drone1/fmu/out/vehicle_odometry", ty["VehicleOdometry"]), qos=reliable)
    t0 = 1_700_000_000_000_000  # µs, ROS time
    # The clock perception.py judges stamps by: fixed 20 ms after the second sample.
    clock_ns = lambda: (t0 + 30_000) * 1000  # noqa: E731
    poses = per.OdometryPoses(ros, "drone1", [0.12, 0.0, 0.0], now_ns=clock_ns)
    # Hostile samples first: one stamped far ahead (it must not become the newest and freeze
    # the order), a NaN position, |q| = 2, one 5 s old; then the two real ones.
    hostile = [(2**63, [1.0, 2.0, -3.0], [1.0, 0.0, 0.0, 0.0]),
               (t0 - 1, [float("nan"), 2.0, -3.0], [1.0, 0.0, 0.0, 0.0]),
               (t0 - 1, [1.0, 2.0, -3.0], [2.0, 0.0, 0.0, 0.0]),
               (t0 - 5_000_000, [1.0, 2.0, -3.0], [1.0, 0.0, 0.0, 0.0])]
    samples = [(t0, [1.0, 2.0, -3.0], [1.0, 0.0, 0.0, 0.0]),
               (t0 + 10_000, [1.1, 2.0, -3.0], [0.9961947, 0.0, 0.0, 0.0871557])]
    deadline = time.monotonic() + 10
    while len(poses.samples) < 2 and time.monotonic() < deadline:
        for us, p, q in hostile + samples:
            odom_w.write(ty["VehicleOdometry"](
                timestamp=us, timestamp_sample=us, pose_frame=1, position=p, q=q, velocity_frame=1,
                velocity=[0.0] * 3, angular_velocity=[0.0] * 3, position_variance=[0.0] * 3,
                orientation_variance=[0.0] * 3, velocity_variance=[0.0] * 3, reset_counter=0, quality=100))
        time.sleep(0.05)
        poses.poll()
    out["odometry_samples"] = len(poses.samples)
    # A replay (--replay): no clock, the 5 s old sample is as good as any.
    replay = per.OdometryPoses(ros, "drone1", [0.12, 0.0, 0.0], now_ns=None)
    deadline = time.monotonic() + 10
    while not replay.samples and time.monotonic() < deadline:
        us, p, q = hostile[3]
        odom_w.write(ty["VehicleOdometry"](
            timestamp=us, timestamp_sample=us, pose_frame=1, position=p, q=q, velocity_frame=1,
            velocity=[0.0] * 3, angular_velocity=[0.0] * 3, position_variance=[0.0] * 3,
            orientation_variance=[0.0] * 3, velocity_variance=[0.0] * 3, reset_counter=0, quality=100))
        time.sleep(0.05)
        replay.poll()
    out["replay_first_stamp_us"] = replay.samples[0][0] // 1000 if replay.samples else None
    out["odometry_skips"] = {k: v for k, v in per.SKIPS.counts.items() if k.startswith("odometry")}
    out["camera_at_first"] = poses.camera_at(t0 * 1000)
    out["camera_at_middle"] = poses.camera_at(t0 * 1000 + 5_000_000)
    out["camera_before"] = poses.camera_at(t0 * 1000 - 1)
    out["camera_long_after"] = poses.camera_at(t0 * 1000 + 200_000_000)

    # Frames: one per encoding, then a malformed one.
    img_w = DataWriter(peer, Topic(peer, "rt/camera/image_raw", ty["Image"]), qos=reliable)
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    frames = []
    gen = per.ros2_frames(ros, "/camera/image_raw", idle_s=1.5, now_ns=lambda: t0 * 1000 + 200_000_000)

    def send(encoding, data, step, stamp_ns, width=3, height=2):
        h = ty["Header"](stamp=ty["Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id="cam")
        img_w.write(ty["Image"](header=h, height=height, width=width, encoding=encoding, is_bigendian=0,
                                step=step, data=list(data)))

    # Discovery: wait until the perception's reader sees the publisher.
    deadline = time.monotonic() + 10
    while not img_w.get_matched_subscriptions() and time.monotonic() < deadline:
        time.sleep(0.02)
    cases = [
        ("rgb8", rgb.tobytes(), 9, rgb),
        ("bgr8", rgb[:, :, ::-1].tobytes(), 9 + 3, None),
        ("rgba8", np.concatenate([rgb, np.full((2, 3, 1), 255, np.uint8)], axis=2).tobytes(), 12, rgb),
        ("mono8", rgb[:, :, 0].tobytes(), 3, np.repeat(rgb[:, :, :1], 3, axis=2)),
        ("rgb8", b"\x00" * 5, 9, None),  # too few bytes: refused
        ("yuv422", b"\x00" * 12, 6, None),  # unknown encoding: refused
    ]
    stamps = []
    for k, (enc, data, step, _) in enumerate(cases):
        if enc == "bgr8":  # padded rows: step 12 for 9 bytes of pixels
            data = b"".join(rgb[r, :, ::-1].tobytes() + b"\xee\xee\xee" for r in range(2))
        stamp = t0 * 1000 + k * 33_000_000
        stamps.append(stamp)
        send(enc, data, step, stamp)
        # One at a time: the reader keeps only the newest frame.
        got = next(gen, None)
        if got is not None:
            frames.append({"name": got[0], "rgb": got[1].tolist(), "stamp_ns": got[2], "encoding": enc})
        if k >= 3:
            break
    # Good pixels, bad stamps (nanosec 4e9, 10 s ahead of the clock, 5 s old), each followed by a
    # good frame (the reader keeps two): only the good ones come out.
    h = ty["Header"](stamp=ty["Time"](sec=t0 // 10**6, nanosec=4_000_000_000), frame_id="cam")
    bad_stamps = [lambda: img_w.write(ty["Image"](header=h, height=2, width=3, encoding="rgb8", is_bigendian=0,
                                                  step=9, data=list(rgb.tobytes())))]
    bad_stamps += [lambda s=s: send("rgb8", rgb.tobytes(), 9, s) for s in (t0 * 1000 + 10 * 10**9,
                                                                            t0 * 1000 - 5 * 10**9)]
    after_bad_stamps = []
    for k, write_bad in enumerate(bad_stamps):
        write_bad()
        send("rgb8", rgb.tobytes(), 9, t0 * 1000 + 150_000_000 + k)
        got = next(gen, None)
        after_bad_stamps.append(None if got is None else got[2])
    out["after_bad_stamps"] = after_bad_stamps
    # The refused ones: nothing comes out, the generator ends on idle.
    for enc, data, step, _ in cases[4:]:
        send(enc, data, step, t0 * 1000)
        time.sleep(0.3)
    rest = list(gen)
    out["frames"] = frames
    out["expected_rgb"] = rgb.tolist()
    out["after_refused"] = len(rest)
    out["frame_skips"] = {k: v for k, v in per.SKIPS.counts.items() if "frame" in k}

    # The grid as an image.
    grid_r = DataReader(peer, Topic(peer, "rt/depthgen/grid", ty["Image"]), qos=reliable)
    pub = per.GridPublisher(ros, "/depthgen/grid")
    grid = [0.5 + 0.25 * i for i in range(28)]
    got = []
    deadline = time.monotonic() + 10
    while not got and time.monotonic() < deadline:
        pub.publish(t0 * 1000 + 123, grid, 4, 7)
        time.sleep(0.05)
        got = grid_r.take(N=10)
    if got:
        g = got[0]
        out["grid_image"] = {"height": g.height, "width": g.width, "encoding": g.encoding, "step": g.step,
                             "stamp": [g.header.stamp.sec, g.header.stamp.nanosec], "frame_id": g.header.frame_id,
                             "values": list(struct.unpack("<28f", bytes(g.data)))}
    out["grid_sent"] = grid
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
