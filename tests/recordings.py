"""Test recordings built in the test itself: a LeRobotDataset in openpi's DROID naming (videos) and MCAP
logs with foxglove images (protobuf) and JSON state, plus ways to damage them."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

FRAMES = 12
CLOSE_AT = 6  # the gripper closes at this frame


def frame_image(t: int, height: int = 48, width: int = 64) -> np.ndarray:
    """A frame whose content says its index: red level 20 t (to 255) and a white block moving right."""
    img = np.zeros((height, width, 3), np.uint8)
    img[:, :, 0] = min(255, 20 * t)
    img[10:20, 5 + 3 * t:15 + 3 * t] = 255
    return img


def make_openpi_dataset(root: Path, episodes: int = 2, frames: int = FRAMES, scenes: list[int] | None = None) -> Path:
    """openpi's DROID naming, videos; with ``scenes``, a ``scene_id`` column (one id per episode)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "exterior_image_1_left": {"dtype": "video", "shape": (48, 64, 3), "names": ["height", "width", "channels"]},
        "wrist_image_left": {"dtype": "video", "shape": (48, 64, 3), "names": ["height", "width", "channels"]},
        "joint_position": {"dtype": "float32", "shape": (7,), "names": None},
        "gripper_position": {"dtype": "float32", "shape": (1,), "names": None},
        "actions": {"dtype": "float32", "shape": (8,), "names": None},
    }
    if scenes is not None:
        features["scene_id"] = {"dtype": "int64", "shape": (1,), "names": None}
    ds = LeRobotDataset.create(repo_id="test/droid-openpi", fps=15, features=features, root=root,
                               robot_type="franka", use_videos=True)
    rng = np.random.default_rng(0)
    for e in range(episodes):
        for t in range(frames):
            img = frame_image(t)
            ds.add_frame({"exterior_image_1_left": img, "wrist_image_left": img[::-1].copy(),
                          "joint_position": rng.normal(size=7).astype(np.float32),
                          "gripper_position": np.array([1.0 if t >= CLOSE_AT else 0.0], np.float32),
                          "actions": rng.normal(size=8).astype(np.float32), "task": f"put the cup in bowl {e}",
                          **({"scene_id": np.array([scenes[e]], np.int64)} if scenes is not None else {})})
        ds.save_episode()
    ds.finalize()
    return root


def _file_descriptor_set(message_class) -> bytes:
    from google.protobuf import descriptor_pb2

    files, seen = descriptor_pb2.FileDescriptorSet(), set()

    def add(fd) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        proto = descriptor_pb2.FileDescriptorProto()
        fd.CopyToProto(proto)
        files.file.append(proto)

    add(message_class.DESCRIPTOR.file)
    return files.SerializeToString()


def make_mcap(path: Path, frames: int = FRAMES, state_lag_ns: int = 5_000_000, gripper_from: int = 0,
              chunk_size: int = 1024, corrupt_frame: int | None = None, open_at: int | None = None,
              pauses: bool = False) -> Path:
    """Images on /camera (foxglove.CompressedImage, protobuf, JPEG at 15 fps); /ee_pose and /gripper as
    JSON, each published ``state_lag_ns`` before its frame; gripper messages only from frame ``gripper_from``;
    frame ``corrupt_frame`` (if given) carries bytes that are no image; the gripper closes at CLOSE_AT and,
    with ``open_at``, opens again there."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap.writer import Writer

    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=chunk_size)
        writer.start()
        image_schema = writer.register_schema("foxglove.CompressedImage", "protobuf",
                                              _file_descriptor_set(CompressedImage))
        json_schema = writer.register_schema("object", "jsonschema", b"{}")
        camera = writer.register_channel("/camera", "protobuf", image_schema)
        pose = writer.register_channel("/ee_pose", "json", json_schema)
        gripper = writer.register_channel("/gripper", "json", json_schema)
        for t in range(frames):
            stamp = 1_000_000_000 + t * 66_666_667
            state_time = stamp - state_lag_ns
            position = {"x": 0.5 + 0.01 * t, "y": 0.0, "z": 0.2 - 0.01 * min(t, CLOSE_AT)}
            if pauses:  # the arm rests while the gripper closes (and opens): frames t..t+2 share one pose
                held = [e for e in (CLOSE_AT, open_at) if e is not None and e <= t]
                moved = t - sum(min(t - e, 2) for e in held)
                position = {"x": 0.5 + 0.01 * moved, "y": 0.0, "z": 0.2 - 0.01 * min(moved, CLOSE_AT)}
            msg = {"pose": {"position": position, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}
            writer.add_message(pose, log_time=state_time, publish_time=state_time, data=json.dumps(msg).encode())
            if t >= gripper_from:
                closed = CLOSE_AT <= t < (open_at if open_at is not None else frames + 1)
                g = {"position": [0.0 if closed else 0.04]}
                writer.add_message(gripper, log_time=state_time, publish_time=state_time, data=json.dumps(g).encode())
            ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(frame_image(t), cv2.COLOR_RGB2BGR))
            blob = b"not a jpeg" if t == corrupt_frame else jpeg.tobytes()
            image = CompressedImage(frame_id="camera", data=blob, format="jpeg")
            image.timestamp.FromNanoseconds(stamp)
            writer.add_message(camera, log_time=stamp, publish_time=stamp, data=image.SerializeToString())
        writer.finish()
    return path


ROS2_COMPRESSED_IMAGE = """std_msgs/Header header
string format
uint8[] data
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
ROS2_FLOAT64 = "float64 data\n"
ROS2_POSE_STAMPED = """std_msgs/Header header
geometry_msgs/Pose pose
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: geometry_msgs/Pose
Point position
Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
"""


def make_ros2_mcap(path: Path, frames: int = FRAMES) -> Path:
    """A ROS 2 log (zstd chunks, as rosbag2 writes): sensor_msgs/CompressedImage on /camera/compressed,
    geometry_msgs/PoseStamped on /ee_pose, std_msgs/Float64 on /gripper."""
    from mcap_ros2.writer import Writer

    with open(path, "wb") as f:
        writer = Writer(f)
        image = writer.register_msgdef("sensor_msgs/msg/CompressedImage", ROS2_COMPRESSED_IMAGE)
        pose = writer.register_msgdef("geometry_msgs/msg/PoseStamped", ROS2_POSE_STAMPED)
        grip = writer.register_msgdef("std_msgs/msg/Float64", ROS2_FLOAT64)
        for t in range(frames):
            stamp = 2_000_000_000 + t * 50_000_000
            header = {"stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9}, "frame_id": "camera"}
            writer.write_message("/ee_pose", pose, {"header": header, "pose": {
                "position": {"x": 0.4 + 0.01 * t, "y": 0.1, "z": 0.3},
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}, log_time=stamp - 1_000_000)
            writer.write_message("/gripper", grip, {"data": 1.0 if t >= CLOSE_AT else 0.0}, log_time=stamp - 1_000_000)
            ok, png = cv2.imencode(".png", cv2.cvtColor(frame_image(t), cv2.COLOR_RGB2BGR))
            writer.write_message("/camera/compressed", image, {"header": header, "format": "png",
                                                                "data": png.tobytes()}, log_time=stamp)
        writer.finish()
    return path


def make_json_image_mcap(path: Path, frames: int = 4) -> Path:
    """foxglove.CompressedImage in JSON (base64 data) with a JSON gripper topic."""
    import base64

    from mcap.writer import Writer

    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        schema = writer.register_schema("foxglove.CompressedImage", "jsonschema", b"{}")
        camera = writer.register_channel("/camera", "json", schema)
        gripper = writer.register_channel("/gripper", "json", schema)
        for t in range(frames):
            stamp = 1_000_000_000 + t * 100_000_000
            writer.add_message(gripper, log_time=stamp, publish_time=stamp,
                               data=json.dumps({"position": [0.0]}).encode())
            ok, png = cv2.imencode(".png", frame_image(t))
            msg = {"timestamp": {"sec": 1, "nsec": 0}, "frame_id": "cam", "format": "png",
                   "data": base64.b64encode(png.tobytes()).decode()}
            writer.add_message(camera, log_time=stamp, publish_time=stamp, data=json.dumps(msg).encode())
        writer.finish()
    return path


# world (x, z) of the /ee_pose track -> pixels at 64 px: u = 200 x - 90, v = 60 - 200 z
CAMERA_64 = [[200.0, 0.0, 0.0, -90.0], [0.0, 0.0, -200.0, 60.0], [0.0, 0.0, 0.0, 1.0]]


def import_can_logs(base: Path, logs: int, calibrated: bool = False) -> Path:
    """``logs`` Can-like MCAP logs (grasp at CLOSE_AT, release at 10, rests around both) imported with
    ``sweet import mcap`` at 64 px, with the CAMERA_64 calibration if ``calibrated``; returns the dataset."""
    from sweet_pipeline.cli import main

    folder = base / "logs"
    folder.mkdir()
    for i in range(logs):
        make_mcap(folder / f"can_{i}.mcap", frames=14, open_at=10, pauses=True)
    extra = []
    if calibrated:
        (base / "calib.json").write_text(json.dumps(CAMERA_64))
        extra = ["--camera-matrix", str(base / "calib.json")]
    dataset = base / "can_dataset"
    assert main(["import", "mcap", str(folder), "--image-topic", "/camera", "--state-topic", "/ee_pose",
                 "--gripper-topic", "/gripper", "--gripper-open", "0.04", "--gripper-closed", "0", "--task", "can",
                 "--image-size", "64", *extra, "--out", str(dataset)]) == 0
    return dataset
