"""Opening a bag and reading its mapped topics: which reader handles which file, and the message types.

- `rosbags` (its `rosbag1` / `rosbag2` readers) reads ROS 1 `.bag` files, ROS 2 bag folders (metadata.yaml;
  sqlite3 or mcap storage) and bare `.db3` / `.mcap` files whose channels are ROS 2 CDR. Message types come
  from the definitions embedded in the bag for the mapped topics (custom types included); types the bag
  does not define (ROS 2 sqlite3 bags before Iron store none) come from `--typestore` (a
  `rosbags.typesys.Stores` name such as ros2_humble) and `--msg-dir` (.msg files, pkg/msg/Name.msg).
  Unlike rosbags' AnyReader, which registers every channel's definition and stops at the first that does
  not parse, an unmapped channel whose definition does not parse (ROS 2 service-event channels
  `<service>/_service_event` store the raw .srv text) is skipped and listed in `skipped_channels`; a
  mapped one is a BadEpisode naming the topic and the first line of the parse error.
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
    skipped_channels: dict[str, str]  # unmapped topic -> why it could not be typed (its definition)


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


def read_bag(
    path: str,
    topics: list[str],
    typestore: str | None,
    msg_types: dict[str, Any],
    optional: tuple[str, ...] = (),
) -> BagContents:
    """Read the mapped `topics` (and the `optional` ones the bag has) of one bag with the reader that
    handles it (module doc)."""
    if use_mcap_library(path):
        return _read_mcap(path, topics, optional)
    return _read_rosbags(path, topics, optional, typestore, msg_types)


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


def _read_rosbags(
    path: str, topics: list[str], optional: tuple[str, ...], store: str | None, msg_types: dict[str, Any]
) -> BagContents:
    from rosbags.rosbag1 import Reader as Reader1
    from rosbags.rosbag2 import Reader as Reader2
    from rosbags.typesys import Stores, get_typestore

    fallback = get_typestore(Stores(store) if store else Stores.EMPTY)
    fallback.register(msg_types)
    ros1 = Path(path).suffix == ".bag"
    try:
        with Reader1(Path(path)) if ros1 else Reader2(Path(path)) as reader:
            topic_types = {c.topic: c.msgtype or "?" for c in reader.connections}
            missing = [t for t in topics if t not in topic_types]
            if missing:
                raise missing_topics_error(path, missing, topic_types)
            wanted = [*topics, *(t for t in optional if t in topic_types and t not in topics)]
            out: dict[str, list[tuple[int, Any]]] = {t: [] for t in wanted}
            conns = [c for c in reader.connections if c.topic in out]
            types, skipped = _bag_types(path, reader.connections, conns, fallback, ros1)
            for c in conns:
                if c.msgtype not in types.fielddefs:
                    raise _no_definition(path, c, store)
            deserialize = types.deserialize_ros1 if ros1 else types.deserialize_cdr
            for conn, receive_ns, raw in reader.messages(connections=conns):
                try:
                    msg = deserialize(raw, conn.msgtype)
                except Exception as e:
                    raise BadEpisode(
                        path, "-", conn.topic, f"cannot deserialise a {conn.msgtype} message ({e})"
                    ) from None
                out[conn.topic].append((int(receive_ns), msg))
    except BadEpisode:
        raise
    except Exception as e:  # rosbags' readers raise many types for truncated or corrupt files
        raise BadEpisode(path, "-", "-", f"cannot read the bag ({type(e).__name__}: {e})") from None
    return BagContents(
        path, "rosbags", {t: normalise_type(ty) for t, ty in topic_types.items()}, out, skipped
    )


def _bag_types(path: str, every: list, mapped: list, fallback, ros1: bool) -> tuple[Any, dict[str, str]]:
    """The type store of the mapped connections: the definitions the bag embeds for them, then --typestore
    / --msg-dir for the types it lacks (never replacing the bag's own). Only the mapped definitions are
    registered (as rosbags' AnyReader registers every one): an unmapped channel whose definition does not
    parse (a ROS 2 service-event channel stores its .srv text) is skipped and listed, a mapped one named."""
    from rosbags.interfaces import MessageDefinitionFormat
    from rosbags.typesys import Stores, get_typestore

    mapped_ids = {id(c) for c in mapped}
    types: dict[str, Any] = {}
    digests: dict[str, tuple[str, str]] = {}
    skipped: dict[str, str] = {}
    for c in every:
        if c.msgdef.format == MessageDefinitionFormat.NONE:
            continue
        try:
            defined = _definitions(c)
        except Exception as e:  # rosbags' parsers raise several types, with the whole text in the message
            begins = next((ln for ln in c.msgdef.data.splitlines() if ln.strip("= ")), "")[:80]
            reason = (
                f"the bag's definition of {c.msgtype} does not parse ({_first_line(e)}; it begins {begins!r})"
            )
            if id(c) in mapped_ids:
                raise BadEpisode(path, "-", c.topic, reason) from None
            skipped[c.topic] = reason
            continue
        if id(c) in mapped_ids:
            types.update(defined)
            if c.digest:
                digests[c.msgtype] = (c.topic, c.digest)
    types.update({k: v for k, v in fallback.fielddefs.items() if k not in types})
    store = get_typestore(Stores.EMPTY)
    store.register(types)
    for msgtype, (topic, digest) in digests.items():
        have = store.generate_msgdef(msgtype)[1] if ros1 else store.hash_rihs01(msgtype)
        if have != digest:
            raise BadEpisode(
                path,
                "-",
                topic,
                f"type {msgtype}: the bag's hash {digest} differs from its definition's {have}",
            )
    return store, skipped


def _definitions(conn) -> dict[str, Any]:
    """The types one connection's embedded definition (.msg text or IDL) defines."""
    from rosbags.interfaces import MessageDefinitionFormat
    from rosbags.typesys import get_types_from_idl, get_types_from_msg

    data = conn.msgdef.data
    if conn.msgdef.format == MessageDefinitionFormat.MSG:
        return get_types_from_msg(data, conn.msgtype)
    sep = "=" * 80 + "\n"
    if not data.startswith(f"{sep}IDL: "):
        return get_types_from_idl(data)
    types: dict[str, Any] = {}
    for block in data.split(sep)[1:]:
        types.update(get_types_from_idl(block.split("\n", 1)[1]))
    return types


def _first_line(err: Exception) -> str:
    """The first line of an error, at most 160 characters (parse errors quote the whole definition)."""
    lines = str(err).strip().splitlines()
    text = f"{type(err).__name__}: {lines[0] if lines else ''}"
    return text if len(text) <= 160 else text[:157] + "..."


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


def _read_mcap(path: str, topics: list[str], optional: tuple[str, ...]) -> BagContents:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    cdr = DecoderFactory()
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                raise BadEpisode(path, "-", "-", "the MCAP file has no summary section (written unindexed?)")
            schemas, channels = summary.schemas, summary.channels
            topic_types = {
                ch.topic: normalise_type(schemas[ch.schema_id].name) if ch.schema_id in schemas else "?"
                for ch in channels.values()
            }
            missing = [t for t in topics if t not in topic_types]
            if missing:
                raise missing_topics_error(path, missing, topic_types)
            wanted = [*topics, *(t for t in optional if t in topic_types and t not in topics)]
            out: dict[str, list[tuple[int, Any]]] = {t: [] for t in wanted}
            for schema, channel, message in reader.iter_messages(topics=wanted, log_time_order=True):
                msg = _decode_mcap(path, schema, channel, message.data, cdr)
                out[channel.topic].append((int(message.log_time), msg))
    except BadEpisode:
        raise
    except Exception as e:  # the mcap library raises several types for truncated or corrupt files
        raise BadEpisode(path, "-", "-", f"cannot read the MCAP file ({type(e).__name__}: {e})") from None
    return BagContents(path, "mcap", topic_types, out, {})


def _decode_mcap(path: str, schema, channel, data: bytes, cdr) -> Any:
    encoding = channel.message_encoding
    if encoding == "json":
        try:
            return _namespace(json.loads(data))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise BadEpisode(path, "-", channel.topic, f"message is not valid JSON ({e})") from None
    if encoding == "cdr":
        try:
            decoder = cdr.decoder_for(encoding, schema)
        except Exception as e:  # mcap_ros2 parses the schema here; its errors quote the whole text
            name = getattr(schema, "name", "?")
            raise BadEpisode(
                path, "-", channel.topic, f"the file's definition of {name} does not parse ({_first_line(e)})"
            ) from None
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
