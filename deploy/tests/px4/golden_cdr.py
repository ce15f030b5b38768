#!/usr/bin/env python3
"""Golden CDR of the px4_msgs messages cfmpc reads and writes, from an independent serializer
(rosbags, ROS 2 CDR from .msg text). The field lists are those of px4_msgs' release/1.15,
release/1.16 and release/1.17 branches (constants and comments left out: they are not on the
wire); only VehicleStatus differs between them.

Prints JSON: {release: {message: {"fields": {...}, "cdr": hex}}}; each message's fields get
distinct values (every byte position tells) so a misplaced or misaligned field shows.
Usage: golden_cdr.py
"""
import json
import sys

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

COMMON = {
    "VehicleOdometry": """
uint64 timestamp
uint64 timestamp_sample
uint8 pose_frame
float32[3] position
float32[4] q
uint8 velocity_frame
float32[3] velocity
float32[3] angular_velocity
float32[3] position_variance
float32[3] orientation_variance
float32[3] velocity_variance
uint8 reset_counter
int8 quality
""",
    "OffboardControlMode": """
uint64 timestamp
bool position
bool velocity
bool acceleration
bool attitude
bool body_rate
bool thrust_and_torque
bool direct_actuator
""",
    "VehicleThrustSetpoint": """
uint64 timestamp
uint64 timestamp_sample
float32[3] xyz
""",
    "VehicleTorqueSetpoint": """
uint64 timestamp
uint64 timestamp_sample
float32[3] xyz
""",
    "ActuatorMotors": """
uint64 timestamp
uint64 timestamp_sample
uint16 reversible_flags
float32[12] control
""",
    "VehicleRatesSetpoint": """
uint64 timestamp
float32 roll
float32 pitch
float32 yaw
float32[3] thrust_body
bool reset_integral
""",
    "VehicleCommand": """
uint64 timestamp
float32 param1
float32 param2
float32 param3
float32 param4
float64 param5
float64 param6
float32 param7
uint32 command
uint8 target_system
uint8 target_component
uint8 source_system
uint16 source_component
uint8 confirmation
bool from_external
""",
}

STATUS_HEAD = """
uint64 timestamp
uint64 armed_time
uint64 takeoff_time
uint8 arming_state
uint8 latest_arming_reason
uint8 latest_disarming_reason
uint64 nav_state_timestamp
uint8 nav_state_user_intention
uint8 nav_state
uint8 executor_in_charge
uint32 valid_nav_states_mask
uint32 can_set_nav_states_mask
uint16 failure_detector_status
uint8 hil_state
uint8 vehicle_type
bool failsafe
bool failsafe_and_user_took_over
uint8 failsafe_defer_state
bool gcs_connection_lost
uint8 gcs_connection_lost_counter
bool high_latency_data_link_lost
bool is_vtol
bool is_vtol_tailsitter
bool in_transition_mode
bool in_transition_to_fw
uint8 system_type
uint8 system_id
uint8 component_id
bool safety_button_available
bool safety_off
bool power_input_valid
bool usb_connected
bool open_drone_id_system_present
bool open_drone_id_system_healthy
bool parachute_system_present
bool parachute_system_healthy
"""
STATUS_TAIL = """
bool rc_calibration_in_progress
bool calibration_enabled
bool pre_flight_checks_pass
"""
STATUS = {
    "1.15": STATUS_HEAD + "bool avoidance_system_required\nbool avoidance_system_valid\n" + STATUS_TAIL,
    "1.16": STATUS_HEAD + STATUS_TAIL,
    "1.17": STATUS_HEAD + STATUS_TAIL,
}

DTYPES = {"uint8": np.uint8, "int8": np.int8, "uint16": np.uint16, "uint32": np.uint32,
          "uint64": np.uint64, "float32": np.float32, "float64": np.float64}


def value(kind, k):
    """A distinct, exactly representable value for field number k."""
    if kind == "bool":
        return k % 2 == 1
    if kind.startswith("float"):
        return (k + 1) * 0.5 + (0.25 if kind == "float64" else 0.0)
    if kind == "int8":
        return -(k % 100) - 1
    if kind == "uint64":
        return 0x0102030405060708 + k
    if kind == "uint32":
        return 0x0A0B0C00 + k
    if kind == "uint16":
        return 0x0D00 + k
    return (k * 7 + 3) % 256


def sample(text):
    fields, k = {}, 0
    for line in text.split("\n"):
        if not line.strip():
            continue
        kind, name = line.split()
        if "[" in kind:
            base, n = kind[:-1].split("[")
            vals = [value(base, k + i) for i in range(int(n))]
            k += int(n)
            fields[name] = (base, vals)
        else:
            fields[name] = (kind, value(kind, k))
            k += 1
    return fields


def main():
    out = {}
    for release in ("1.15", "1.16", "1.17"):
        store = get_typestore(Stores.EMPTY)
        msgs = dict(COMMON, VehicleStatus=STATUS[release])
        types = {}
        for name, text in msgs.items():
            types.update(get_types_from_msg(text, f"px4_msgs/msg/{name}"))
        store.register(types)
        out[release] = {}
        for name, text in msgs.items():
            fields = sample(text)
            kwargs = {}
            for field, (kind, v) in fields.items():
                if isinstance(v, list):
                    kwargs[field] = np.array(v, dtype=DTYPES[kind])
                else:
                    kwargs[field] = v
            typename = f"px4_msgs/msg/{name}"
            msg = store.types[typename](**kwargs)
            cdr = bytes(store.serialize_cdr(msg, typename))
            out[release][name] = {"fields": {f: v for f, (_, v) in fields.items()}, "cdr": cdr.hex()}
    # The goal cfmpc --mission-topic reads: ROS 2's own geometry_msgs/PoseStamped.
    ros = get_typestore(Stores.ROS2_HUMBLE)
    T = ros.types
    goal = T["geometry_msgs/msg/PoseStamped"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=-7, nanosec=123456789),
                                        frame_id="map"),
        pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=1.5, y=-2.25, z=3.0),
                                         orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.5, w=0.75)))
    out["ros2"] = {"PoseStamped": {
        "fields": {"header": {"stamp": {"sec": -7, "nanosec": 123456789}, "frame_id": "map"},
                   "pose": {"position": {"x": 1.5, "y": -2.25, "z": 3.0},
                            "orientation": {"x": 0.0, "y": 0.0, "z": 0.5, "w": 0.75}}},
        "cdr": bytes(ros.serialize_cdr(goal, "geometry_msgs/msg/PoseStamped")).hex()}}
    json.dump(out, sys.stdout, indent=1)


if __name__ == "__main__":
    main()
