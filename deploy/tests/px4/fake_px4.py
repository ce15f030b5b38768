#!/usr/bin/env python3
"""A fake PX4 on an independent DDS implementation (Cyclone DDS, PyPI `cyclonedds`): publishes
the odometry of a vehicle over uXRCE-DDS topic and type names, records what cfmpc publishes,
and prints it as JSON for the Rust test to judge.

Scenario: `--seconds` of odometry at `--rate` Hz of a vehicle hovering level at 1.5 m, facing
north (NED q = identity), optionally moving north at `--north-speed` m/s; then silence for
`--silence` s (cfmpc must stop its heartbeat and setpoints). Times are relative to the first
odometry sample, measured on this process' clock.

Usage: fake_px4.py --release 1.16 [--namespace NS] [--seconds 2] [--silence 1.5]
"""
import argparse
import json
import math
import sys
import time
import types
from dataclasses import dataclass

import cyclonedds.idl.types as t
from cyclonedds.core import Qos, Policy
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration


def json_value(v):
    """Lists as lists, NaN as null (JSON has no NaN)."""
    if isinstance(v, (list, tuple)):
        return [json_value(x) for x in v]
    if isinstance(v, float) and v != v:
        return None
    return v


def px4(name):
    return "px4_msgs::msg::dds_::%s_" % name


@dataclass
class VehicleOdometry(IdlStruct, typename=px4("VehicleOdometry")):
    timestamp: t.uint64
    timestamp_sample: t.uint64
    pose_frame: t.uint8
    position: t.array[t.float32, 3]
    q: t.array[t.float32, 4]
    velocity_frame: t.uint8
    velocity: t.array[t.float32, 3]
    angular_velocity: t.array[t.float32, 3]
    position_variance: t.array[t.float32, 3]
    orientation_variance: t.array[t.float32, 3]
    velocity_variance: t.array[t.float32, 3]
    reset_counter: t.uint8
    quality: t.int8


@dataclass
class OffboardControlMode(IdlStruct, typename=px4("OffboardControlMode")):
    timestamp: t.uint64
    position: bool
    velocity: bool
    acceleration: bool
    attitude: bool
    body_rate: bool
    thrust_and_torque: bool
    direct_actuator: bool


@dataclass
class VehicleThrustSetpoint(IdlStruct, typename=px4("VehicleThrustSetpoint")):
    timestamp: t.uint64
    timestamp_sample: t.uint64
    xyz: t.array[t.float32, 3]


@dataclass
class VehicleTorqueSetpoint(IdlStruct, typename=px4("VehicleTorqueSetpoint")):
    timestamp: t.uint64
    timestamp_sample: t.uint64
    xyz: t.array[t.float32, 3]


@dataclass
class ActuatorMotors(IdlStruct, typename=px4("ActuatorMotors")):
    timestamp: t.uint64
    timestamp_sample: t.uint64
    reversible_flags: t.uint16
    control: t.array[t.float32, 12]


@dataclass
class VehicleRatesSetpoint(IdlStruct, typename=px4("VehicleRatesSetpoint")):
    timestamp: t.uint64
    roll: t.float32
    pitch: t.float32
    yaw: t.float32
    thrust_body: t.array[t.float32, 3]
    reset_integral: bool


@dataclass
class VehicleCommand(IdlStruct, typename=px4("VehicleCommand")):
    timestamp: t.uint64
    param1: t.float32
    param2: t.float32
    param3: t.float32
    param4: t.float32
    param5: t.float64
    param6: t.float64
    param7: t.float32
    command: t.uint32
    target_system: t.uint8
    target_component: t.uint8
    source_system: t.uint8
    source_component: t.uint16
    confirmation: t.uint8
    from_external: bool


# VehicleStatus: 1.15 has the two avoidance flags, 1.16 and 1.17 (message version 1) do not.
STATUS_FIELDS = """timestamp uint64, armed_time uint64, takeoff_time uint64, arming_state uint8,
latest_arming_reason uint8, latest_disarming_reason uint8, nav_state_timestamp uint64,
nav_state_user_intention uint8, nav_state uint8, executor_in_charge uint8, valid_nav_states_mask uint32,
can_set_nav_states_mask uint32, failure_detector_status uint16, hil_state uint8, vehicle_type uint8,
failsafe bool, failsafe_and_user_took_over bool, failsafe_defer_state uint8, gcs_connection_lost bool,
gcs_connection_lost_counter uint8, high_latency_data_link_lost bool, is_vtol bool, is_vtol_tailsitter bool,
in_transition_mode bool, in_transition_to_fw bool, system_type uint8, system_id uint8, component_id uint8,
safety_button_available bool, safety_off bool, power_input_valid bool, usb_connected bool,
open_drone_id_system_present bool, open_drone_id_system_healthy bool, parachute_system_present bool,
parachute_system_healthy bool, AVOIDANCE, rc_calibration_in_progress bool, calibration_enabled bool,
pre_flight_checks_pass bool"""


def status_class(name, avoidance):
    """The VehicleStatus IDL struct of one layout, from STATUS_FIELDS."""
    annotations = {}
    for item in STATUS_FIELDS.replace("\n", " ").split(","):
        item = item.strip()
        if item == "AVOIDANCE":
            if avoidance:
                annotations["avoidance_system_required"] = bool
                annotations["avoidance_system_valid"] = bool
            continue
        field, kind = item.split()
        annotations[field] = bool if kind == "bool" else getattr(t, kind)
    cls = types.new_class(name, (IdlStruct,), {"typename": px4("VehicleStatus")},
                          lambda ns: ns.update(__annotations__=annotations))
    return dataclass(cls)


VehicleStatusV15 = status_class("VehicleStatusV15", True)
VehicleStatusV16 = status_class("VehicleStatusV16", False)


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: t.int32
    nanosec: t.uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: t.float64
    y: t.float64
    z: t.float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: t.float64
    y: t.float64
    z: t.float64
    w: t.float64


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point
    orientation: Quaternion


@dataclass
class PoseStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseStamped_"):
    header: Header
    pose: Pose


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--release", required=True)
    ap.add_argument("--namespace", default="")
    ap.add_argument("--domain", type=int, default=0)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--north-speed", type=float, default=0.0)
    ap.add_argument("--yaw-deg", type=float, default=0.0, help="heading (NED yaw: 0 north, 90 east)")
    ap.add_argument("--silence", type=float, default=1.5)
    ap.add_argument("--wait-for-cfmpc", type=float, default=20.0)
    ap.add_argument("--goal", help="X,Y: publish one geometry_msgs/PoseStamped on /goal_pose (reliable) at 0.2 s")
    ap.add_argument("--status", action="store_true",
                    help="publish vehicle_status at 10 Hz; arm and enter offboard on cfmpc's commands")
    ap.add_argument("--pilot-at", type=float,
                    help="at this time (s from the first odometry) the pilot takes the vehicle (--pilot-action)")
    ap.add_argument("--pilot-action", choices=["position", "disarm"], default="position")
    ap.add_argument("--future-sample-at", type=float,
                    help="at this time one odometry sample stamped 2^64-1 us (a corrupted stamp)")
    ap.add_argument("--old-from", type=float,
                    help="from this time odometry is delivered on time but stamped 5 s old")
    ap.add_argument("--odometry-gap", metavar="START,LENGTH",
                    help="no odometry for LENGTH s from START; 0.3 s in, PX4's failsafe lands the vehicle")
    a = ap.parse_args()
    ns = "/" + a.namespace.strip("/") if a.namespace.strip("/") else ""
    dp = DomainParticipant(a.domain)
    # PX4's writers: best effort. Its readers here ask for reliable delivery, the strictest
    # request a PX4 build could make: cfmpc's writers must offer it.
    best_effort = Qos(Policy.Reliability.BestEffort, Policy.Durability.Volatile, Policy.History.KeepLast(5))
    reliable = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.Durability.Volatile,
                   Policy.History.KeepLast(1000))
    odom_w = DataWriter(dp, Topic(dp, "rt%s/fmu/out/vehicle_odometry" % ns, VehicleOdometry), qos=best_effort)
    inbound = {
        "offboard_control_mode": OffboardControlMode,
        "vehicle_thrust_setpoint": VehicleThrustSetpoint,
        "vehicle_torque_setpoint": VehicleTorqueSetpoint,
        "actuator_motors": ActuatorMotors,
        "vehicle_rates_setpoint": VehicleRatesSetpoint,
        "vehicle_command": VehicleCommand,
    }
    readers = {name: DataReader(dp, Topic(dp, "rt%s/fmu/in/%s" % (ns, name), cls), qos=reliable)
               for name, cls in inbound.items()}
    received = {name: [] for name in inbound}
    status_cls = VehicleStatusV15 if a.release == "1.15" else VehicleStatusV16
    status_topic = "rt%s/fmu/out/vehicle_status%s" % (ns, "" if a.release == "1.15" else "_v1")
    status_w = DataWriter(dp, Topic(dp, status_topic, status_cls), qos=best_effort) if a.status else None
    fields = [f for f in status_cls.__dataclass_fields__]
    goal_w = DataWriter(dp, Topic(dp, "rt/goal_pose", PoseStamped), qos=reliable) if a.goal else None
    t0 = None

    def poll():
        now = time.monotonic() - (t0 or time.monotonic())
        for name, r in readers.items():
            for s in r.take(N=1000):
                if not hasattr(s, "timestamp"):
                    continue
                d = {k: json_value(v) for k, v in s.__dict__.items() if k != "sample_info"}
                d["t"] = now
                received[name].append(d)

    # cfmpc's heartbeat starts at start-up: wait for it (discovery done both ways).
    deadline = time.monotonic() + a.wait_for_cfmpc
    while not received["offboard_control_mode"] and time.monotonic() < deadline:
        poll()
        time.sleep(0.01)
    heartbeat_before_odometry = len(received["offboard_control_mode"])
    for v in received.values():
        v.clear()
    t0 = time.monotonic()
    half = math.radians(a.yaw_deg) / 2.0
    q = [math.cos(half), 0.0, 0.0, math.sin(half)]
    period = 1.0 / a.rate
    k = 0
    status_k = 0
    goal_k = 0
    gap = tuple(float(v) for v in a.odometry_gap.split(",")) if a.odometry_gap else None
    # The vehicle as PX4 would hold it: it follows every command that reaches it, as a real PX4
    # with a live heartbeat does; the pilot and the failsafe change it too.
    vehicle = {"armed": False, "nav_state": 4, "failsafe": False}
    applied = 0
    pilot_done = False
    future_done = False
    while True:
        now = time.monotonic() - t0
        if now >= a.seconds:
            break
        in_gap = gap is not None and gap[0] <= now < gap[0] + gap[1]
        if in_gap and now >= gap[0] + 0.3:
            vehicle.update(nav_state=18, failsafe=True)  # AUTO_LAND
        if in_gap:
            k = int(now / period) + 1
        elif now >= k * period:
            sample_us = int(time.time() * 1e6)
            if a.future_sample_at is not None and not future_done and now >= a.future_sample_at:
                sample_us = 2**64 - 1
                future_done = True
            elif a.old_from is not None and now >= a.old_from:
                sample_us -= 5_000_000
            odom_w.write(VehicleOdometry(
                timestamp=sample_us, timestamp_sample=sample_us, pose_frame=1,
                position=[a.north_speed * now, 0.0, -1.5], q=q, velocity_frame=1,
                velocity=[a.north_speed, 0.0, 0.0], angular_velocity=[0.0, 0.0, 0.0],
                position_variance=[0.0] * 3, orientation_variance=[0.0] * 3, velocity_variance=[0.0] * 3,
                reset_counter=0, quality=100))
            k += 1
        poll()
        if goal_w is not None and goal_k == 0 and now >= 0.2:
            gx, gy = (float(v) for v in a.goal.split(","))
            goal_w.write(PoseStamped(header=Header(stamp=Time(sec=0, nanosec=0), frame_id="map"),
                                     pose=Pose(position=Point(x=gx, y=gy, z=0.0),
                                               orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))))
            goal_k += 1
        for c in received["vehicle_command"][applied:]:
            if c["command"] == 176 and c["param2"] == 6.0:
                vehicle.update(nav_state=14, failsafe=False)
            elif c["command"] == 400:
                vehicle["armed"] = c["param1"] == 1.0
        applied = len(received["vehicle_command"])
        if a.pilot_at is not None and not pilot_done and now >= a.pilot_at:
            if a.pilot_action == "position":
                vehicle["nav_state"] = 2  # POSCTL
            else:
                vehicle["armed"] = False
            pilot_done = True
        if status_w is not None and now >= status_k * 0.1:
            values = {f: (False if status_cls.__dataclass_fields__[f].type is bool else 0) for f in fields}
            values.update(timestamp=int(time.time() * 1e6), system_id=1, component_id=1,
                          arming_state=2 if vehicle["armed"] else 1, nav_state=vehicle["nav_state"],
                          failsafe=vehicle["failsafe"])
            status_w.write(status_cls(**values))
            status_k += 1
        time.sleep(0.001)
    end = time.monotonic() + a.silence
    while time.monotonic() < end:
        poll()
        time.sleep(0.005)
    json.dump({"vehicle": vehicle, "odometry_sent": k, "odometry_seconds": a.seconds,
               "heartbeat_before_odometry": heartbeat_before_odometry, "received": received}, sys.stdout)


if __name__ == "__main__":
    main()
