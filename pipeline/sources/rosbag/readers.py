"""Opening a bag and reading its mapped topics: which reader handles which file, and the message types.

- `rosbags` (`rosbags.highlevel.AnyReader`) reads ROS 1 `.bag` files, ROS 2 bag folders (metadata.yaml;
  sqlite3 or mcap storage) and bare `.db3` / `.mcap` files whose channels are ROS 2 CDR. Message types come
  from the definitions embedded in the bag (AnyReader registers them, custom types included); types the bag
  does not define (ROS 2 sqlite3 bags before Iron store none) come from `--typestore` (a
  `rosbags.typesys.Stores` name such as ros2_humble) and `--msg-dir` (.msg files, pkg/msg/Name.msg).
- the `mcap` library reads a bare `.mcap` that rosbags cannot: one with a channel in another encoding (json,
  as written by Foxglove tools and bridges) or a schema encoding rosbags does not know (jsonschema,
  protobuf); rosbags refuses such files ("Profile is not ros2") or fails on their schemas (KeyError). JSON messages become attribute objects with the same field names; CDR channels in such a file
  are decoded by `mcap_ros2`. Other message encodings are refused with the channel named.

Both return a `BagContents`: every topic of the bag with its type, and the mapped topics' messages with
their receive (log) times. Everything unreadable is a BadEpisode naming the file and the topic or key.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from pipeline.sources.base import BadEpisode

ROSBAGS_SCHEMA_ENCODINGS = ("ros2msg", "ros2idl", "omgidl", "")


@dataclasses.dataclass
class BagContents:
    path: str
    reader: str  # "rosbags" or "mcap"
    topic_types: dict[str, str]  # every topic of the bag -> message type (pkg/msg/Name)
    messages: dict[str, list[tuple[int, Any]]]  # mapped topic -> [(receive ns, message)] in bag order


def normalise_type(name: str) -> str:
    """'sensor_msgs/JointState' -> 'sensor_msgs/msg/JointState' (ROS 1 / some MCAP writers omit 'msg')."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def load_msg_dir(folder: str | None) -> dict[str, Any]:
    """Message types from `folder/**/<pkg>/msg/<Name>.msg` (rosbags fielddefs, keyed pkg/msg/Name)."""
    if not folder:
        return {}
    from rosbags.typesys import get_types_from_msg

    root = Path(folder)
    if not root.is_dir():
        raise ValueError(f"--msg-dir {folder}: not a directory")
    types: dict[str, Any] = {}
    files = sorted(p for p in root.rglob("*.msg") if p.parent.name == "msg")
    if not files:
        raise ValueError(f"--msg-dir {folder}: no <pkg>/msg/<Name>.msg files under it")
    for path in files:
        name = f"{path.parent.parent.name}/msg/{path.stem}"
        try:
            types.update(get_types_from_msg(path.read_text(), name))
        except Exception as e:  # rosbags' parser raises several types; name the file
            raise ValueError(f"--msg-dir {path}: not a valid .msg definition of {name} ({e})") from None
    return types


def read_bag(path: str, topics: list[str], typestore: str | None, msg_types: dict[str, Any]) -> BagContents:
    """Read the mapped `topics` of one bag with the reader that handles it (module doc)."""
    if use_mcap_library(path):
        return _read_mcap(path, topics)
    return _read_rosbags(path, topics, typestore, msg_types)


def use_mcap_library(path: str) -> bool:
    """True for a bare .mcap that rosbags does not read: a profile other than ros2, or a channel or schema
    in another encoding."""
    p = Path(path)
    if p.is_dir() or p.suffix != ".mcap":
        return False
    from mcap.reader import make_reader

    try:
        with p.open("rb") as f:
            reader = make_reader(f)
            profile, summary = reader.get_header().profile, reader.get_summary()
    except (
        Exception
    ):  # no readable header or summary (truncated, unindexed): rosbags scans or names the damage
        return False
    if summary is None:
        return False
    schemas = summary.schemas
    return profile != "ros2" or any(
        ch.message_encoding != "cdr"
        or (ch.schema_id in schemas and schemas[ch.schema_id].encoding not in ROSBAGS_SCHEMA_ENCODINGS)
        for ch in summary.channels.values()
    )


def missing_topics_error(path: str, missing: list[str], topic_types: dict[str, str]) -> BadEpisode:
    present = ", ".join(f"{t} ({ty})" for t, ty in sorted(topic_types.items())) or "none"
    return BadEpisode(path, "-", "topics", f"mapped topics {missing} are not in the bag; it has: {present}")


def _read_rosbags(path: str, topics: list[str], store: str | None, msg_types: dict[str, Any]) -> BagContents:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    fallback = get_typestore(Stores(store) if store else Stores.EMPTY)
    fallback.register(msg_types)
    out: dict[str, list[tuple[int, Any]]] = {t: [] for t in topics}
    try:
        with AnyReader([Path(path)], default_typestore=fallback) as reader:
            topic_types = {t: info.msgtype or "?" for t, info in reader.topics.items()}
            missing = [t for t in topics if t not in topic_types]
            if missing:
                raise missing_topics_error(path, missing, topic_types)
            # types the bag does not define: from --typestore / --msg-dir (never replacing the bag's own)
            known = reader.typestore.fielddefs
            reader.typestore.register({k: v for k, v in fallback.fielddefs.items() if k not in known})
            conns = [c for c in reader.connections if c.topic in out]
            for c in conns:
                if c.msgtype not in reader.typestore.fielddefs:
                    raise _no_definition(path, c, store)
            for conn, receive_ns, raw in reader.messages(connections=conns):
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                except Exception as e:
                    raise BadEpisode(
                        path, "-", conn.topic, f"cannot deserialise a {conn.msgtype} message ({e})"
                    ) from None
                out[conn.topic].append((int(receive_ns), msg))
    except BadEpisode:
        raise
    except Exception as e:  # rosbags' readers raise many types for truncated or corrupt files
        raise BadEpisode(path, "-", "-", f"cannot read the bag ({type(e).__name__}: {e})") from None
    return BagContents(path, "rosbags", {t: normalise_type(ty) for t, ty in topic_types.items()}, out)


def _no_definition(path: str, conn, store: str | None) -> BadEpisode:
    from rosbags.interfaces import MessageDefinitionFormat

    embedded = conn.msgdef.format != MessageDefinitionFormat.NONE
    pkg, name = conn.msgtype.split("/")[0], conn.msgtype.split("/")[-1]
    return BadEpisode(
        path,
        "-",
        conn.topic,
        f"message type {conn.msgtype} has no definition: "
        + ("not among the bag's" if embedded else "the bag embeds none (ROS 2 sqlite3 bags before Iron)")
        + f", not in --typestore ({store or 'not given'}) nor --msg-dir; give --typestore (e.g. ros2_humble) "
        f"for standard types and --msg-dir DIR with DIR/{pkg}/msg/{name}.msg for custom ones",
    )


def _read_mcap(path: str, topics: list[str]) -> BagContents:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: dict[str, list[tuple[int, Any]]] = {t: [] for t in topics}
    cdr = DecoderFactory()
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            schemas, channels = summary.schemas, summary.channels
            topic_types = {
                ch.topic: normalise_type(schemas[ch.schema_id].name) if ch.schema_id in schemas else "?"
                for ch in channels.values()
            }
            missing = [t for t in topics if t not in topic_types]
            if missing:
                raise missing_topics_error(path, missing, topic_types)
            for schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
                msg = _decode_mcap(path, schema, channel, message.data, cdr)
                out[channel.topic].append((int(message.log_time), msg))
    except BadEpisode:
        raise
    except Exception as e:  # the mcap library raises several types for truncated or corrupt files
        raise BadEpisode(path, "-", "-", f"cannot read the MCAP file ({type(e).__name__}: {e})") from None
    return BagContents(path, "mcap", topic_types, out)


def _decode_mcap(path: str, schema, channel, data: bytes, cdr) -> Any:
    encoding = channel.message_encoding
    if encoding == "json":
        try:
            return _namespace(json.loads(data))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise BadEpisode(path, "-", channel.topic, f"message is not valid JSON ({e})") from None
    if encoding == "cdr":
        decoder = cdr.decoder_for(encoding, schema)
        if decoder is not None:
            return decoder(data)
    raise BadEpisode(
        path,
        "-",
        channel.topic,
        f"message encoding {encoding!r} (schema {getattr(schema, 'encoding', None)!r}) is not supported; "
        "supported: cdr with a ros2msg schema, json",
    )


def _namespace(value: Any) -> Any:
    """JSON -> attribute objects like deserialised ROS messages (image bytes stay base64 text until decoded)."""
    if isinstance(value, dict):
        return SimpleNamespace(**{k: _namespace(v) for k, v in value.items()})
    if isinstance(value, list):
        return [_namespace(v) for v in value]
    return value
