"""Read MCAP logs (one file = one episode) into recorded episodes, with the ``mcap`` package.

Images: foxglove ``CompressedImage`` (JSON or protobuf) or ROS 2 ``sensor_msgs/msg/CompressedImage``
(decoded by ``mcap-protobuf-support`` / ``mcap-ros2-support``; JSON by the small factory below).
State: an end-effector pose topic (foxglove ``PoseInFrame`` / ``geometry_msgs/msg/PoseStamped`` or JSON
with the same ``pose.position`` / ``pose.orientation`` fields), a gripper topic (a number at a configured
field, e.g. ``position[0]`` of a ``JointState``, ``data`` of a ``Float64``), optional joint and action topics.

Alignment: each camera frame gets the latest message of every state topic at or before the frame's
log time, if that message is at most ``tolerance_s`` older; frames without one are dropped and
counted. Actions: the action topic where one is named, else derived (the end-effector displacement
to the next kept frame plus the gripper signal; ``meta['actions']`` says which).

Damage: files are read sequentially with ``validate_crcs=True``. A truncated file (``EndOfFile``,
``RecordLengthLimitExceeded``), bad magic (``InvalidMagic``) or a failed CRC refuses the whole episode
with "N messages read up to offset X": an episode is never silently shortened.
"""

from __future__ import annotations

import base64
import json
import re
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sweet_pipeline.data.lerobot_source import square_resize
from sweet_pipeline.data.schema import Episode
from sweet_pipeline.errors import InputError


@dataclass(frozen=True)
class McapTopics:
    """Which topics and fields hold what (configuration of the mcap source)."""

    image: str
    pose: str | None = None
    gripper: str | None = None
    joints: str | None = None
    action: str | None = None
    pose_field: str = "pose"  # message path to a pose with position.{x,y,z} and orientation.{x,y,z,w}
    gripper_field: str = "position[0]"
    joints_field: str = "position"
    action_field: str = "data"
    gripper_open: float = 0.0
    gripper_closed: float = 1.0
    tolerance_s: float = 0.05

    def __post_init__(self) -> None:
        if self.gripper is None:
            raise ValueError("the mcap source needs a gripper topic (keyframes follow gripper transitions)")
        if self.gripper_open == self.gripper_closed:
            raise ValueError(f"gripper_open and gripper_closed are both {self.gripper_open}: the gripper signal "
                             "is mapped between them")
        if not (0.0 < self.tolerance_s <= 10.0):
            raise ValueError(f"tolerance_s {self.tolerance_s}: choose a value in (0, 10] seconds")


# configuration and CLI names (episode_sources keys, sweet import mcap options) -> McapTopics fields
OPTION_FIELDS = {"image_topic": "image", "state_topic": "pose", "gripper_topic": "gripper", "joint_topic": "joints",
                 "action_topic": "action", "pose_field": "pose_field", "gripper_field": "gripper_field",
                 "gripper_open": "gripper_open", "gripper_closed": "gripper_closed", "tolerance_s": "tolerance_s"}


def topics_from_options(options: dict) -> McapTopics:
    """McapTopics from options by their configuration names (None = the default); ValueError for an unknown
    option, a missing topic or a bad value."""
    unknown = set(options) - set(OPTION_FIELDS)
    if unknown:
        raise ValueError(f"unknown MCAP option(s) {sorted(unknown)}; known: {', '.join(OPTION_FIELDS)}")
    if not options.get("image_topic"):
        raise ValueError("the mcap source needs an image topic (image_topic)")
    return McapTopics(**{OPTION_FIELDS[k]: v for k, v in options.items() if v is not None})


@dataclass
class McapStats:
    """Per-file counts, for logs and metadata."""

    messages: int = 0
    frames: int = 0
    kept: int = 0
    dropped_no_state: dict[str, int] = field(default_factory=dict)


class _JsonDecoderFactory:
    """JSON-encoded channels (foxglove's JSON schemas): bytes -> dict."""

    def decoder_for(self, message_encoding: str, schema) -> Callable[[bytes], Any] | None:
        return json.loads if message_encoding == "json" else None


def _decoder_factories() -> list:
    from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
    from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

    return [_JsonDecoderFactory(), ProtobufDecoderFactory(), Ros2DecoderFactory()]


_PATH_PART = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+)\])?")


def get_field(message: Any, path: str, where: str, topic: str) -> Any:
    """``pose.position.x`` / ``position[0]`` from a dict (JSON), a protobuf or a ROS 2 message."""
    value = message
    for part in path.split("."):
        m = _PATH_PART.fullmatch(part)
        if m is None:
            raise ValueError(f"field path {path!r}: bad part {part!r}")
        name, index = m.group(1), m.group(2)
        try:
            value = value[name] if isinstance(value, dict) else getattr(value, name)
            if index is not None:
                value = value[int(index)]
        except (KeyError, AttributeError, IndexError, TypeError) as exc:
            raise InputError(where, f"message has no field {path!r} ({type(exc).__name__} at {part!r})",
                             field=topic) from exc
    return value


def _pose_row(message: Any, fld: str, where: str, topic: str) -> list[float]:
    pose = get_field(message, fld, where, topic) if fld else message
    return [float(get_field(pose, f"position.{a}", where, topic)) for a in "xyz"] + \
        [float(get_field(pose, f"orientation.{a}", where, topic)) for a in "xyzw"]


def _image_bytes(message: Any, where: str, topic: str) -> bytes:
    data = get_field(message, "data", where, topic)
    if isinstance(data, str):  # foxglove JSON: base64
        return base64.b64decode(data)
    return bytes(data)


def _decode_image(blob: bytes, where: str, topic: str, log_time: int) -> np.ndarray:
    import cv2

    frame = cv2.imdecode(np.frombuffer(blob, dtype=np.uint8), cv2.IMREAD_COLOR) if blob else None
    if frame is None:
        raise InputError(where, f"image at log time {log_time} ns does not decode (jpeg/png expected)", field=topic)
    return cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)


def _read_messages(path: Path, topics: list[str]) -> tuple[dict[str, list[tuple[int, Any]]], int]:
    """All decoded messages of ``topics`` by topic, in log-time order; refuses a damaged file whole."""
    from mcap.exceptions import EndOfFile, InvalidMagic, McapError, RecordLengthLimitExceeded
    from mcap.reader import NonSeekingReader
    from mcap.stream_reader import CRCValidationError

    out: dict[str, list[tuple[int, Any]]] = {t: [] for t in topics}
    count = 0
    seen_topics: set[str] = set()
    with open(path, "rb") as stream:
        try:
            factories = _decoder_factories()
            reader = NonSeekingReader(stream, validate_crcs=True, decoder_factories=factories)
            for _, channel, message, decoded in _iter_decoded(path, reader, factories, seen_topics, topics):
                out[channel.topic].append((int(message.log_time), decoded))
                count += 1
        except InvalidMagic as exc:
            raise InputError(path, f"not an MCAP file (bad magic: {exc})", field="magic") from exc
        except (EndOfFile, RecordLengthLimitExceeded, CRCValidationError, McapError, EOFError, struct.error) as exc:
            # a record cut short surfaces as EndOfFile or as struct's "unpack requires a buffer"
            kind = "failed CRC" if isinstance(exc, CRCValidationError) else \
                "truncated" if isinstance(exc, EndOfFile | EOFError | struct.error) else type(exc).__name__
            detail = str(exc).strip() or type(exc).__name__
            raise InputError(path, f"damaged MCAP ({kind}: {detail}); {count} messages read up "
                             f"to offset {stream.tell()}; the episode is refused, not shortened",
                             field="records") from exc
    for messages in out.values():
        messages.sort(key=lambda item: item[0])
    missing = [t for t in topics if t not in seen_topics]
    if missing:
        raise InputError(path, f"topic {missing[0]!r} absent; the file has: {', '.join(sorted(seen_topics)) or 'none'}",
                         field=missing[0])
    return out, count


def _iter_decoded(path: Path, reader, factories: list, seen: set[str], wanted: list[str]):
    """Decoded messages of ``wanted`` topics (decoder cached per channel); records every topic met, to name
    absent ones. Messages of other topics are skipped undecoded."""
    decoders: dict[int, Callable] = {}
    # file order, not log-time order: the latter buffers, and the count before damage would read 0
    for schema, channel, message in reader.iter_messages(log_time_order=False):
        seen.add(channel.topic)
        if channel.topic not in wanted:
            continue
        decoder = decoders.get(channel.id)
        if decoder is None:
            decoder = next((d for f in factories if (d := f.decoder_for(channel.message_encoding, schema))), None)
            if decoder is None:
                raise InputError(path, f"no decoder for encoding {channel.message_encoding!r} "
                                 f"(schema {schema.name if schema else None!r})", field=channel.topic)
            decoders[channel.id] = decoder
        try:
            decoded = decoder(message.data)
        except Exception as exc:  # protobuf, ROS 2 CDR and JSON decoders each raise their own types
            raise InputError(path, f"message at log time {message.log_time} ns does not decode as "
                             f"{schema.name if schema else channel.message_encoding} ({type(exc).__name__}: {exc})",
                             field=channel.topic) from exc
        yield schema, channel, message, decoded


def _latest_at_or_before(times: np.ndarray, t: int, tolerance_ns: int) -> int | None:
    i = int(np.searchsorted(times, t, side="right")) - 1
    return i if i >= 0 and t - times[i] <= tolerance_ns else None


def read_mcap_episode(path: Path, topics: McapTopics, image_size: int, task: str = "recorded",
                      episode_index: int = 0) -> tuple[Episode, McapStats]:
    """One MCAP file -> one recorded episode (frames aligned to state within the tolerance)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file (an MCAP log)")
    names = [t for t in (topics.image, topics.pose, topics.gripper, topics.joints, topics.action) if t]
    by_topic, count = _read_messages(path, list(dict.fromkeys(names)))
    stats = McapStats(messages=count, frames=len(by_topic[topics.image]))
    where = str(path)
    tol = int(topics.tolerance_s * 1e9)
    series: dict[str, tuple[np.ndarray, list]] = {}
    for role, topic in (("pose", topics.pose), ("gripper", topics.gripper), ("joints", topics.joints),
                        ("action", topics.action)):
        if topic:
            msgs = by_topic[topic]
            series[role] = (np.array([t for t, _ in msgs], dtype=np.int64), [m for _, m in msgs])
    rows: dict[str, list] = {"image": [], "pose": [], "gripper": [], "joints": [], "action": [], "time": []}
    for log_time, message in by_topic[topics.image]:
        picks = {}
        for role, (times, msgs) in series.items():
            i = _latest_at_or_before(times, log_time, tol)
            if i is None:
                stats.dropped_no_state[role] = stats.dropped_no_state.get(role, 0) + 1
                break
            picks[role] = msgs[i]
        else:
            frame = _decode_image(_image_bytes(message, where, topics.image), where, topics.image, log_time)
            rows["image"].append(square_resize(frame, image_size))
            rows["time"].append(log_time)
            if "pose" in picks:
                rows["pose"].append(_pose_row(picks["pose"], topics.pose_field, where, topics.pose))
            rows["gripper"].append(float(get_field(picks["gripper"], topics.gripper_field, where, topics.gripper)))
            if "joints" in picks:
                rows["joints"].append([float(v) for v in get_field(picks["joints"], topics.joints_field, where,
                                                                   topics.joints)])
            if "action" in picks:
                rows["action"].append([float(v) for v in np.atleast_1d(
                    get_field(picks["action"], topics.action_field, where, topics.action))])
    stats.kept = len(rows["image"])
    if stats.kept < 2:
        dropped = ", ".join(f"{k}: {v}" for k, v in stats.dropped_no_state.items()) or "none"
        raise InputError(path, f"{stats.kept} of {stats.frames} camera frames have every state topic within "
                         f"{topics.tolerance_s} s at or before them (dropped for lack of: {dropped})",
                         field=getattr(topics, max(stats.dropped_no_state, key=stats.dropped_no_state.get,
                                                   default="image")))
    span = topics.gripper_closed - topics.gripper_open
    gripper = np.asarray(rows["gripper"])
    signal = np.clip(2.0 * (gripper - topics.gripper_open) / span - 1.0, -1.0, 1.0)
    pose = np.asarray(rows["pose"]) if rows["pose"] else None
    proprio = [p for p in (pose, np.asarray(rows["joints"]) if rows["joints"] else None) if p is not None]
    proprio = np.concatenate([*proprio, gripper[:, None]], axis=1)
    if rows["action"]:
        actions, action_kind = np.asarray(rows["action"]), f"topic {topics.action}"
    else:  # derived: displacement to the next kept frame (zero at the end) and the gripper signal
        delta = np.zeros((stats.kept, 3)) if pose is None else np.diff(pose[:, :3], axis=0, append=pose[-1:, :3])
        actions, action_kind = np.concatenate([delta, signal[:, None]], axis=1), "derived: eef delta + gripper"
    times = np.asarray(rows["time"], dtype=np.int64)
    fps = float((len(times) - 1) / max((times[-1] - times[0]) / 1e9, 1e-9))
    episode = Episode(
        task=task, seed=-1, images=np.stack(rows["image"]), actions=actions, proprio=proprio, gripper_signal=signal,
        eef_pos=None if pose is None else pose[:, :3], eef_quat=None if pose is None else pose[:, 3:7],
        source=f"mcap:{path.name}",
        meta={"episode_index": episode_index, "actions": action_kind, "fps": round(fps, 3),
              "frames_dropped": dict(stats.dropped_no_state), "start_time_ns": int(times[0])},
    )
    episode.validate(where, episode_index)
    return episode, stats


def mcap_files(path: Path) -> list[Path]:
    """A file, or every ``*.mcap`` in a folder (sorted by name: one episode each)."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise InputError(path, "no such file or folder (MCAP logs)")
    files = sorted(path.glob("*.mcap"))
    if not files:
        raise InputError(path, "folder holds no *.mcap files")
    return files


def read_mcap(path: Path, topics: McapTopics, image_size: int, task: str = "recorded",
              progress: bool = True) -> Iterator[tuple[Episode, McapStats]]:
    from tqdm import tqdm

    for i, file in enumerate(tqdm(mcap_files(path), desc="reading MCAP", disable=not progress)):
        yield read_mcap_episode(file, topics, image_size, task, episode_index=i)
