"""Raw messages out of a recorded bag: rosbag2 folders (mcap or sqlite3) and bare .mcap files.

`rosbags.highlevel.AnyReader` does the normal reading. It refuses a damaged mcap (truncated, bad CRC,
missing summary), so for those we fall back to a streaming read with the `mcap` library that keeps every
complete record before the damage and says what was lost.
"""
from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from ..config import ConfigError, parse_yaml

log = logging.getLogger(__name__)


class BagError(RuntimeError):
    """A bag cannot be read at all (missing, not a bag, unreadable from the first byte)."""


class MissingTopicError(BagError):
    def __init__(self, role: str, topic: str, present: dict[str, str]):
        listing = '\n'.join(f'  {t}  [{ty}]' for t, ty in sorted(present.items())) or '  (none)'
        super().__init__(f'required {role} topic {topic!r} is not in the bag; topics present:\n{listing}')
        self.role, self.topic, self.present = role, topic, present


@dataclass(frozen=True)
class RawMessage:
    topic: str
    msgtype: str
    recv_ns: int       # the bag's log time (receive time)
    raw: bytes | memoryview


@dataclass
class ReadStatus:
    """What a read saw: complete, or where it stopped and what was lost."""

    complete: bool = True
    damage: str | None = None                              # what went wrong, for the report
    lost: dict[str, int] = field(default_factory=dict)     # per topic, when the bag's metadata tells
    last_good_ns: int | None = None


def _storage_of(path: Path) -> str:
    if path.is_file():
        if path.suffix == '.mcap':
            return 'mcap'
        raise BagError(f'{path}: expected a rosbag2 folder or a .mcap file (for sqlite3 pass the bag folder)')
    if not path.is_dir():
        raise BagError(f'{path}: no such bag')
    meta = path / 'metadata.yaml'
    if meta.exists() and not meta.is_file():   # a FIFO would block every reader; a folder, a device: no bag
        raise BagError(f'{meta}: not a regular file ({_file_kind(meta)}); a bag folder\'s metadata.yaml must be '
                       'a YAML file')
    if meta.is_file():
        return str(_bag_info(path).get('storage_identifier', 'unknown'))
    if list(path.glob('*.mcap')):
        return 'mcap'
    raise BagError(f'{path}: not a rosbag2 folder (no metadata.yaml and no .mcap file)')


def _file_kind(path: Path) -> str:
    import stat

    mode = path.stat().st_mode
    for test, name in ((stat.S_ISDIR, 'a folder'), (stat.S_ISFIFO, 'a FIFO'), (stat.S_ISSOCK, 'a socket'),
                       (stat.S_ISCHR, 'a character device'), (stat.S_ISBLK, 'a block device')):
        if test(mode):
            return name
    return 'not a regular file'


def _bag_info(path: Path) -> dict[str, Any]:
    """The `rosbag2_bagfile_information` mapping of a bag folder's metadata.yaml; BagError if it is not
    UTF-8 YAML of that shape (binary garbage, a list, a syntax error)."""
    meta = path / 'metadata.yaml'
    try:
        text = meta.read_bytes().decode('utf-8')
        doc = parse_yaml(text, str(meta))
    except ConfigError as exc:   # too large, too deep, an alias bomb, or not YAML
        raise BagError(str(exc)) from exc
    except UnicodeDecodeError as exc:
        raise BagError(f'{meta}: not a text file ({exc})') from exc
    except yaml.YAMLError as exc:
        raise BagError(f'{meta}: not valid YAML: {" ".join(str(exc).split())}') from exc
    except OSError as exc:
        raise BagError(f'{meta}: cannot read: {exc}') from exc
    info = doc.get('rosbag2_bagfile_information') if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        raise BagError(f'{meta}: expected a mapping with a rosbag2_bagfile_information mapping, got '
                       f'{type(doc).__name__}' + (' without it' if isinstance(doc, dict) else ''))
    return info


def _metadata_counts(path: Path) -> dict[str, int]:
    if not path.is_dir() or not (path / 'metadata.yaml').is_file():
        return {}
    counts = {}
    for t in _bag_info(path).get('topics_with_message_count') or []:
        try:
            counts[str(t['topic_metadata']['name'])] = int(t['message_count'])
        except (TypeError, KeyError, ValueError):
            continue   # only used to say how much a damaged bag lost
    return counts


def _latched_topics(connections) -> set[str]:
    """Topics recorded from a transient-local (latched) publisher (/robot_description, /tf_static), from the
    offered QoS profiles the recorder stored; anything unexpected there counts as not latched."""
    out = set()
    for c in connections:
        for q in getattr(getattr(c, 'ext', None), 'offered_qos_profiles', None) or []:
            durability = getattr(getattr(q, 'durability', None), 'value', getattr(q, 'durability', None))
            if durability == 1:          # QosDurability.TRANSIENT_LOCAL
                out.add(c.topic)
    return out


class BagSource:
    """Open a bag, list its topics, iterate raw messages, deserialize them."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.storage = _storage_of(self.path)
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self.status = ReadStatus()
        self._reader: AnyReader | None = None
        self._salvage_files: list[Path] = []
        self.latched: set[str] = set()
        try:
            self._reader = AnyReader([self.path], default_typestore=self.typestore)
            self._reader.open()
            self.topics = {t: i.msgtype for t, i in self._reader.topics.items()}
            self.counts = {t: int(i.msgcount) for t, i in self._reader.topics.items()}
            self.latched = _latched_topics(self._reader.connections)
        except Exception as exc:  # noqa: BLE001 - rosbags raises many types on hostile files
            if self.storage != 'mcap' or not isinstance(exc, AnyReaderError):
                raise BagError(f'{self.path}: cannot open {self.storage} bag: {type(exc).__name__}: {exc}') from exc
            self._reader = None
            self._salvage_files = [self.path] if self.path.is_file() else sorted(self.path.glob('*.mcap'))
            self.status = ReadStatus(complete=False, damage=f'damaged mcap ({exc}); reading what precedes it')
            log.warning('%s: %s', self.path, self.status.damage)
            self.topics, self.counts = self._scan_salvage()

    # -- normal path -------------------------------------------------------------------------------------
    def messages(self, topics: list[str]) -> Iterator[RawMessage]:
        """Raw messages of `topics` in log-time order (file order for a damaged mcap); sets `status`."""
        if self._reader is None:
            yield from self._salvage_messages(set(topics))
            return
        conns = [c for c in self._reader.connections if c.topic in topics]
        seen = 0
        try:
            for conn, recv_ns, raw in self._reader.messages(connections=conns):
                seen = recv_ns
                yield RawMessage(conn.topic, conn.msgtype, recv_ns, raw)
        except Exception as exc:  # noqa: BLE001 - sqlite/mcap decoders raise many kinds; keep what was read
            self.status = ReadStatus(complete=False, damage=f'read stopped: {type(exc).__name__}: {exc}',
                                     last_good_ns=seen)
            log.warning('%s: %s', self.path, self.status.damage)

    def deserialize(self, msg: RawMessage) -> Any:
        if self._reader is not None:
            return self._reader.deserialize(msg.raw, msg.msgtype)
        return self.typestore.deserialize_cdr(msg.raw, msg.msgtype)

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def __enter__(self) -> BagSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- damaged mcap ------------------------------------------------------------------------------------
    def _records(self) -> Iterator[Any]:
        from mcap.stream_reader import StreamReader

        for f in self._salvage_files:
            with f.open('rb') as fh:
                try:
                    yield from StreamReader(fh, validate_crcs=True).records
                except Exception as exc:  # noqa: BLE001 - EndOfFile, CRC, bad record: the damage point
                    self.status.damage = (f'{f.name}: unreadable from byte {fh.tell()} of {f.stat().st_size} '
                                          f'({type(exc).__name__}: {exc or "truncated"}); later data lost')
                    return

    def _scan_salvage(self) -> tuple[dict[str, str], dict[str, int]]:
        from mcap.records import Channel, Message, Schema

        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        counts: dict[str, int] = {}
        for rec in self._records():
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message) and rec.channel_id in channels:
                topic = channels[rec.channel_id].topic
                counts[topic] = counts.get(topic, 0) + 1
        topics = {}
        for ch in channels.values():
            schema = schemas.get(ch.schema_id)
            if schema is None:
                continue
            topics[ch.topic] = schema.name
            self._register(schema)
        expected = _metadata_counts(self.path)
        self.status.lost = {t: n - counts.get(t, 0) for t, n in expected.items() if n > counts.get(t, 0)}
        self._channels = {cid: (ch.topic, topics.get(ch.topic)) for cid, ch in channels.items()}
        return topics, counts

    def _register(self, schema: Any) -> None:
        if schema.name in self.typestore.types or schema.encoding != 'ros2msg':
            return
        try:
            text = schema.data.decode().split('\n=====')[0]
            self.typestore.register(get_types_from_msg(text, schema.name))
        except Exception as exc:  # noqa: BLE001 - an unparsable schema only matters if its topic is used
            log.warning('%s: cannot register message type %s: %s', self.path, schema.name, exc)

    def _salvage_messages(self, topics: set[str]) -> Iterator[RawMessage]:
        from mcap.records import Message

        for rec in self._records():
            if isinstance(rec, Message) and rec.channel_id in self._channels:
                topic, msgtype = self._channels[rec.channel_id]
                if topic in topics and msgtype is not None:
                    self.status.last_good_ns = rec.log_time
                    yield RawMessage(topic, msgtype, rec.log_time, rec.data)
