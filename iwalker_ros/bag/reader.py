"""
Read rosbag2 MCAP bags (ours, rosbag2's, the ``rosbags`` library's) without rosbag2.

``BagReader(path)`` takes a bag directory (``metadata.yaml`` + ``*.mcap``) or one ``.mcap``
file and yields ``BagMessage`` tuples in log-time order across all files and chunks, reading
one chunk at a time (memory stays bounded by the chunks that overlap in time). Messages stay
raw CDR bytes; ``deserialize`` turns one into a Python message of an installed type (rclpy is
imported only then).
"""
from collections import namedtuple
import heapq
import importlib
from pathlib import Path

import yaml

from . import mcapio
from .msgdefs import full_type

BagMessage = namedtuple('BagMessage', 'topic type data log_time publish_time sequence')
TopicInfo = namedtuple(
    'TopicInfo', 'name type count offered_qos_profiles type_description_hash definition')


class BagError(RuntimeError):
    """A bag that cannot be read, with the reason."""


def parse_qos_profiles(value):
    """Offered QoS profiles as a list of dicts from metadata (v9 list or older YAML string)."""
    if not value:
        return []
    if isinstance(value, str):
        try:
            value = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            raise BagError(f'offered_qos_profiles is not valid YAML: {exc}') from None
    return list(value or [])


class McapFile:
    """Index of one MCAP file: schemas, channels, chunk indexes, statistics."""

    def __init__(self, path):
        """Open and index ``path``; raise BagError if it is not a finished MCAP file."""
        self.path = Path(path)
        try:
            self._f = open(self.path, 'rb')
        except OSError as exc:
            raise BagError(f"cannot open '{self.path}': {exc.strerror}") from None
        try:
            self._index()
        except mcapio.McapFormatError as exc:
            self._f.close()
            raise BagError(f"'{self.path}': {exc}") from None
        except BagError:
            self._f.close()
            raise

    def close(self):
        """Close the file."""
        self._f.close()

    def _read(self, pos, n):
        self._f.seek(pos)
        data = self._f.read(n)
        if len(data) != n:
            raise mcapio.McapFormatError(f'file ends at {pos + len(data)}, expected {pos + n}')
        return data

    def _index(self):
        f = self._f
        f.seek(0, 2)
        size = f.tell()
        head = self._read(0, min(size, 8 + 9))
        if head[:8] != mcapio.MAGIC:
            raise BagError(f"'{self.path}' is not an MCAP file (bad magic)")
        _, hlen = mcapio._REC.unpack_from(head, 8)
        self.profile, self.library = mcapio.parse_header(self._read(17, hlen))
        self.data_start = 17 + hlen
        self.schemas, self.channels, self.chunk_indexes = {}, {}, []
        self.statistics = None
        tail = self._read(size - 37, 37) if size >= self.data_start + 37 else b''
        if (len(tail) != 37 or tail[-8:] != mcapio.MAGIC or tail[0] != mcapio.OP_FOOTER):
            raise BagError(
                f"'{self.path}' has no footer: the recorder did not finish it (killed?). "
                f"Rebuild it with 'iwalker record --recover {self.path.parent}'")
        summary_start, _, _ = mcapio.parse_footer(tail[9:29])
        self.data_end = summary_start or size - 37
        self.unchunked = False
        if summary_start:
            summary = self._read(summary_start, size - 37 - summary_start)
            for op, _, body in mcapio.iter_records(summary):
                if self._take_definition(op, body):
                    pass
                elif op == mcapio.OP_CHUNK_INDEX:
                    self.chunk_indexes.append(mcapio.parse_chunk_index(body))
                elif op == mcapio.OP_STATISTICS:
                    self.statistics = mcapio.parse_statistics(body)
        if not self.chunk_indexes or not self.channels:
            self._scan()

    def _scan(self):
        """Index by reading the whole data section (no usable summary)."""
        self.unchunked = True
        data = self._read(self.data_start, self.data_end - self.data_start)
        self._scanned = []
        for op, _, body in mcapio.iter_records(data):
            self._scan_record(op, body)

    def _take_definition(self, op, body):
        """Keep a Schema or Channel record (summary or data section); False for others."""
        if op == mcapio.OP_SCHEMA:
            s = mcapio.parse_schema(body)
            self.schemas[s['id']] = s
        elif op == mcapio.OP_CHANNEL:
            c = mcapio.parse_channel(body)
            self.channels[c['id']] = c
        else:
            return False
        return True

    def _scan_record(self, op, body):
        if self._take_definition(op, body):
            pass
        elif op == mcapio.OP_MESSAGE:
            self._scanned.append(mcapio.parse_message(body))
        elif op == mcapio.OP_CHUNK:
            records = mcapio.chunk_records(mcapio.parse_chunk(body))
            for op2, _, body2 in mcapio.iter_records(records):
                self._scan_record(op2, body2)
        elif op == mcapio.OP_DATA_END:
            return

    def message_counts(self):
        """{channel id: count} from statistics (or counted while scanning)."""
        if self.statistics and self.statistics['channel_counts']:
            return dict(self.statistics['channel_counts'])
        counts = {}
        if self.unchunked:
            for m in self._scanned:
                counts[m[0]] = counts.get(m[0], 0) + 1
        return counts

    def chunk_messages(self, ci, channels):
        """Sorted (log, seq, cid, pub, data) of one chunk, only ``channels``."""
        f = self._f
        f.seek(ci['chunk_start_offset'])
        raw = f.read(ci['chunk_length'])
        out = []
        for op, _, body in mcapio.iter_records(raw):
            if op != mcapio.OP_CHUNK:
                continue
            records = mcapio.chunk_records(mcapio.parse_chunk(body))
            for op2, _, b2 in mcapio.iter_records(records):
                if op2 == mcapio.OP_MESSAGE:
                    cid, seq, log, pub, data = mcapio.parse_message(b2)
                    if cid in channels:
                        out.append((log, seq, cid, pub, data))
        out.sort(key=lambda m: m[0])
        return out

    def iter_messages(self, channels, start=None, end=None):
        """(log, seq, cid, pub, data) in log-time order, lazily chunk by chunk."""
        if self.unchunked:
            msgs = sorted(((log, seq, cid, pub, data)
                           for cid, seq, log, pub, data in self._scanned if cid in channels),
                          key=lambda m: m[0])
            for m in msgs:
                if (start is None or m[0] >= start) and (end is None or m[0] <= end):
                    yield m
            return
        pending = sorted(
            (ci for ci in self.chunk_indexes
             if (start is None or ci['message_end_time'] >= start)
             and (end is None or ci['message_start_time'] <= end)
             and (not ci['message_index_offsets']
                  or any(c in channels for c in ci['message_index_offsets']))),
            key=lambda ci: ci['message_start_time'])
        heap, serial, i = [], 0, 0
        while heap or i < len(pending):
            while i < len(pending) and (
                    not heap or pending[i]['message_start_time'] <= heap[0][0]):
                for m in self.chunk_messages(pending[i], channels):
                    heapq.heappush(heap, (m[0], serial, m))
                    serial += 1
                i += 1
            _, _, m = heapq.heappop(heap)
            if (start is None or m[0] >= start) and (end is None or m[0] <= end):
                yield m


class BagReader:
    """A rosbag2 bag directory (or a single .mcap) opened for reading."""

    def __init__(self, path):
        """Open the bag: metadata.yaml if present, then every MCAP file it lists."""
        self.path = Path(path)
        if not self.path.exists():
            raise BagError(f"bag '{self.path}' does not exist")
        self.metadata = None
        if self.path.is_dir():
            meta = self.path / 'metadata.yaml'
            if meta.is_file():
                try:
                    self.metadata = yaml.safe_load(meta.read_text())[
                        'rosbag2_bagfile_information']
                except (yaml.YAMLError, KeyError, TypeError) as exc:
                    raise BagError(f"'{meta}' is not rosbag2 metadata: {exc}") from None
                storage = self.metadata.get('storage_identifier')
                if storage != 'mcap':
                    raise BagError(f"bag '{self.path}' uses storage '{storage}'; only mcap is "
                                   'supported')
                names = self.metadata.get('relative_file_paths') or []
                paths = [self.path / n for n in names]
            else:
                paths = sorted(self.path.glob('*.mcap'), key=_split_index)
            if not paths:
                raise BagError(f"bag directory '{self.path}' holds no .mcap file")
        else:
            paths = [self.path]
        missing = [str(p) for p in paths if not p.is_file()]
        if missing:
            raise BagError(f"bag '{self.path}' lists missing files: {', '.join(missing)}")
        self.files = []
        try:
            for p in paths:
                self.files.append(McapFile(p))
        except BagError:
            self.close()
            raise
        self._build_topics()

    def _build_topics(self):
        meta_topics = {}
        for t in (self.metadata or {}).get('topics_with_message_count') or []:
            tm = t['topic_metadata']
            meta_topics[tm['name']] = tm
        self.topics = {}
        self._channel_topic = []   # per file: {cid: topic}
        counts = {}
        for f in self.files:
            cmap = {}
            fcounts = f.message_counts()
            for cid, ch in f.channels.items():
                schema = f.schemas.get(ch['schema_id'])
                if schema is None:
                    raise BagError(f"'{f.path}': channel '{ch['topic']}' has no schema")
                cmap[cid] = ch['topic']
                counts[ch['topic']] = counts.get(ch['topic'], 0) + fcounts.get(cid, 0)
                if ch['topic'] in self.topics:
                    continue
                tm = meta_topics.get(ch['topic'], {})
                qos = tm.get('offered_qos_profiles')
                if qos is None:
                    qos = ch['metadata'].get('offered_qos_profiles', '')
                self.topics[ch['topic']] = TopicInfo(
                    ch['topic'], full_type(schema['name']), 0, parse_qos_profiles(qos),
                    tm.get('type_description_hash', ch['metadata'].get('topic_type_hash', '')),
                    schema['data'].decode('utf-8', 'replace'))
            self._channel_topic.append(cmap)
        for name, info in self.topics.items():
            self.topics[name] = info._replace(count=counts.get(name, 0))

    @property
    def message_count(self):
        """Messages in the bag's files."""
        return sum(t.count for t in self.topics.values())

    @property
    def start_time(self):
        """Earliest log time (ns) or None for an empty bag."""
        starts = [_stat(f, 'start') for f in self.files if f.message_counts()]
        starts = [s for s in starts if s is not None]
        return min(starts) if starts else None

    @property
    def end_time(self):
        """Latest log time (ns) or None."""
        ends = [_stat(f, 'end') for f in self.files if f.message_counts()]
        ends = [e for e in ends if e is not None]
        return max(ends) if ends else None

    def messages(self, topics=None, start=None, end=None):
        """Yield BagMessage in log-time order; ``topics`` filters by name, start/end in ns."""
        wanted = None if topics is None else set(topics)
        if wanted is not None:
            unknown = wanted - set(self.topics)
            if unknown:
                raise BagError(f"topics not in bag '{self.path}': {', '.join(sorted(unknown))}"
                               f" (it has: {', '.join(sorted(self.topics))})")
        iters = []
        for k, f in enumerate(self.files):
            cmap = self._channel_topic[k]
            chans = {cid for cid, t in cmap.items() if wanted is None or t in wanted}
            iters.append(((m, k) for m in f.iter_messages(chans, start, end)))
        for (log, seq, cid, pub, data), k in heapq.merge(*iters, key=lambda x: x[0][0]):
            topic = self._channel_topic[k][cid]
            yield BagMessage(topic, self.topics[topic].type, data, log, pub, seq)

    def close(self):
        """Close all files."""
        for f in self.files:
            f.close()
        self.files = []

    def __enter__(self):
        """Context manager."""
        return self

    def __exit__(self, *exc):
        """Close."""
        self.close()


def _stat(f, key):
    if f.statistics and f.statistics['message_count']:
        return f.statistics[key]
    if f.chunk_indexes:
        return (min if key == 'start' else max)(
            ci['message_start_time' if key == 'start' else 'message_end_time']
            for ci in f.chunk_indexes)
    if f.unchunked and f._scanned:
        return (min if key == 'start' else max)(m[2] for m in f._scanned)
    return None


def _split_index(path):
    stem = path.stem
    tail = stem.rsplit('_', 1)[-1]
    return (int(tail) if tail.isdigit() else 0, stem)


def message_class(type_name):
    """Import the Python class of an installed message type ('pkg/msg/Type')."""
    pkg, kind, name = full_type(type_name).split('/')
    try:
        module = importlib.import_module(f'{pkg}.{kind}')
        return getattr(module, name)
    except (ImportError, AttributeError):
        raise BagError(f"message type '{type_name}' is not installed (no Python module "
                       f"'{pkg}.{kind}' with class '{name}')") from None


def deserialize(msg_or_data, type_name=None):
    """Deserialize a BagMessage (or CDR bytes + type name) with rclpy."""
    from rclpy.serialization import deserialize_message
    if isinstance(msg_or_data, BagMessage):
        data, type_name = msg_or_data.data, msg_or_data.type
    else:
        data = msg_or_data
    return deserialize_message(bytes(data), message_class(type_name))
