"""A recording folder's images in one MCAP file: ``foxglove.RawImage`` messages in lz4 chunks.

Why (``benchmarks/io.py`` measures it): a 1936x1216 PNG pair takes ~30-40 ms to decode on one
core, more than the vision chain; the same pair as raw pixels in lz4 chunks decodes in a few
ms, stays lossless, and Foxglove opens the file as it is (it decompresses chunks itself). The
price is size: sensor noise leaves lz4 about half of the raw bytes (~2.6 MB a pair against
~1 MB as PNG).

Layout of ``recording.mcap`` (``cathtrack-images-mcap/1``, metadata record
``cathtrack-images``):

* ``/<camera>/image``: ``foxglove.RawImage`` (``mono8``, ``mono16``, ``bgr8``), one per camera
  and frame, ``log_time`` = the frame's ``t_ns``;
* ``/<camera>/mask`` (optional): the exact silhouette, ``RawImage`` ``mono8`` 0/255;
* ``/<camera>/calibration``, ``/tf`` once and ``/field`` per frame, for Foxglove only (the
  folder's ``frames.csv`` stays the source of the times and fields).

Every message is its own chunk, so a frame is read by seeking to its chunks through the
summary's chunk index and decompressing only those. The reader parses chunk and
message records and the RawImage wire format itself: the generic ``mcap`` reader plus protobuf
decoding copies each image four times and takes ~3x longer. Chunk CRCs are checked. A file
without summary (a writer killed mid-way) is indexed by a linear scan up to the damage; frames
past it read as missing.
"""

from __future__ import annotations

import io
import struct
import threading
import zlib
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import lz4.frame
import numpy as np
import zstandard

MAGIC = b"\x89MCAP0\r\n"  # MCAP specification, "Magic"
IMAGES_FORMAT = "cathtrack-images-mcap/1"
METADATA_NAME = "cathtrack-images"
# One message per chunk (the writer closes a chunk once it holds >= CHUNK_SIZE bytes): a frame
# decompresses only its own images, and a damaged chunk costs one image, not several frames.
CHUNK_SIZE = 1

# MCAP record opcodes (specification, "Records")
_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x02, 0x03, 0x04, 0x05, 0x06
_OP_DATA_END = 0x0F

# RawImage encodings this store writes and reads: (dtype, channels)
ENCODINGS = {"mono8": (np.uint8, 1), "mono16": (np.uint16, 1), "bgr8": (np.uint8, 3)}


def image_topic(camera: str) -> str:
    return f"/{camera}/image"


def mask_topic(camera: str) -> str:
    return f"/{camera}/mask"


def encoding_of(image: np.ndarray) -> str:
    """The RawImage encoding that stores ``image`` exactly (uint8/uint16 grey, uint8 BGR)."""
    if image.ndim == 2 and image.dtype == np.uint8:
        return "mono8"
    if image.ndim == 2 and image.dtype == np.uint16:
        return "mono16"
    if image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8:
        return "bgr8"
    raise ValueError(
        f"an MCAP image store keeps uint8/uint16 grey or uint8 BGR images, got "
        f"{image.dtype} {image.shape}"
    )


# ------------------------------------------------------------------------------------- wire
def _varint(buf, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        b = buf[pos]
        pos += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, pos
        shift += 7


def parse_raw_image(data) -> tuple[int, int, str, int, memoryview]:
    """(width, height, encoding, step, pixel bytes) of a serialised ``foxglove.RawImage``.

    Protobuf wire format (fields: 2 width, 3 height, 5 step fixed32; 4 encoding, 6 data
    length-delimited; others skipped); the pixels stay a view into ``data``.
    """
    mv = memoryview(data)
    pos, end = 0, len(mv)
    width = height = step = 0
    encoding = ""
    pixels = mv[0:0]
    while pos < end:
        key, pos = _varint(mv, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(mv, pos)
        elif wire == 5:
            value = int.from_bytes(mv[pos : pos + 4], "little")
            pos += 4
        elif wire == 1:
            value = int.from_bytes(mv[pos : pos + 8], "little")
            pos += 8
        elif wire == 2:
            n, pos = _varint(mv, pos)
            value = mv[pos : pos + n]
            pos += n
        else:
            raise ValueError(f"RawImage: unsupported protobuf wire type {wire}")
        if pos > end:
            raise ValueError("RawImage: message truncated")
        if number == 2:
            width = int(value)
        elif number == 3:
            height = int(value)
        elif number == 5:
            step = int(value)
        elif number == 4:
            encoding = bytes(value).decode("utf-8")
        elif number == 6:
            pixels = value
    return width, height, encoding, step, pixels


def raw_image_array(data, where: str) -> np.ndarray:
    """A serialised RawImage as a writable array: a view into ``data`` when that is a writable
    buffer holding the rows without padding (the store's decompressed chunks), else a copy."""
    w, h, enc, step, px = parse_raw_image(data)
    if enc not in ENCODINGS:
        raise ValueError(f"{where}: raw image encoding {enc!r} is not one this store writes")
    dtype, ch = ENCODINGS[enc]
    row = w * ch * np.dtype(dtype).itemsize
    if w <= 0 or h <= 0 or step < row or len(px) < step * h:
        raise ValueError(f"{where}: raw image of {len(px)} bytes does not hold {w}x{h} {enc}")
    shape = (h, w, ch) if ch > 1 else (h, w)
    stored = np.dtype(dtype).newbyteorder("<")  # RawImage data is little-endian (mono16)
    aligned = np.frombuffer(px, np.uint8, count=1).ctypes.data % stored.itemsize == 0
    if not px.readonly and step == row and aligned:
        # no copy: saves ~0.3 ms an image; the array keeps the chunk's buffer alive
        img = np.frombuffer(px, stored, count=w * h * ch).reshape(shape)
        return img if stored == np.dtype(dtype) else img.astype(dtype)
    rows = np.frombuffer(px, np.uint8, count=step * h).reshape(h, step)[:, :row]
    return np.ascontiguousarray(rows).view(stored).reshape(shape).astype(dtype)


# ------------------------------------------------------------------------------------ reader
class McapImageStore:
    """Reads the images (and masks) of frames by ``t_ns`` from a store written by
    :class:`McapImageWriter`. Thread-safe (one lock around the file); picklable (the file is
    reopened where it is unpickled)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise ValueError(f"{self.path}: image store missing")
        self._lock = threading.Lock()
        self._f = None
        # ``damage``: why the file is incomplete ('' when it has its summary)
        self.topics, self._chunks, self.damage = _index(self.path)
        self._start = np.array([c[1] for c in self._chunks], dtype=np.int64)
        self._end = np.array([c[2] for c in self._chunks], dtype=np.int64)

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_f"] = None
        state["_lock"] = None
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def cameras_with(self, kind: str = "image") -> list[str]:
        """Cameras that have a ``/<camera>/<kind>`` channel."""
        return sorted(t.split("/")[1] for t in self.topics.values() if t.endswith(f"/{kind}"))

    def read(self, t_ns: int, topics: Iterable[str]) -> dict[str, np.ndarray]:
        """Topic -> image of the messages at ``log_time == t_ns`` on ``topics`` (absent ones are
        left out). ``ValueError`` names the chunk when it is damaged."""
        want = {cid for cid, topic in self.topics.items() if topic in set(topics)}
        t = int(t_ns)
        hits = np.flatnonzero((self._start <= t) & (self._end >= t))
        out: dict[str, np.ndarray] = {}
        with self._lock:
            if self._f is None:
                self._f = open(self.path, "rb")
            for k in hits:
                offset, _s, _e, channel_ids = self._chunks[k]
                if channel_ids is not None and not (want & channel_ids):
                    continue
                for cid, log_time, data in _chunk_messages(self._f, offset, self.path):
                    if log_time == t and cid in want:
                        topic = self.topics[cid]
                        out[topic] = raw_image_array(data, f"{self.path.name}: {topic} t_ns={t}")
        return out


def _read_exact(f, n: int, path: Path, what: str) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise ValueError(f"{path}: {what} is cut off (the file is truncated)")
    return data


def _chunk_header(f, path: Path) -> tuple[int, int, int, int, str, int]:
    """After a chunk's opcode and length: (start, end, uncompressed size, crc, compression,
    compressed size); the file is left at the compressed records."""
    start, end, usize, crc = struct.unpack("<QQQI", _read_exact(f, 28, path, "chunk header"))
    (n,) = struct.unpack("<I", _read_exact(f, 4, path, "chunk header"))
    compression = _read_exact(f, n, path, "chunk header").decode("ascii", "replace")
    (csize,) = struct.unpack("<Q", _read_exact(f, 8, path, "chunk header"))
    return start, end, usize, crc, compression, csize


def _decompress(data: bytes, compression: str, usize: int, where: str) -> bytes:
    try:
        if compression == "lz4":
            # a bytearray: writable, so the images can be views into it (raw_image_array)
            out = lz4.frame.decompress(data, return_bytearray=True)
        elif compression == "zstd":
            out = bytearray(zstandard.ZstdDecompressor().decompress(data, max_output_size=usize))
        elif compression == "":
            out = data
        else:
            raise ValueError(f"{where}: unknown chunk compression {compression!r}")
    except (RuntimeError, zstandard.ZstdError) as e:  # lz4 raises RuntimeError
        raise ValueError(f"{where}: chunk data is damaged ({e})") from None
    if len(out) != usize:
        raise ValueError(f"{where}: chunk holds {len(out)} bytes, its header says {usize}")
    return out


def _chunk_records(f, offset: int, path: Path) -> tuple[bytes, int]:
    """The decompressed, CRC-checked records of the chunk record at ``offset``."""
    where = f"{path}: chunk at byte {offset}"
    f.seek(offset)
    op, _length = struct.unpack("<BQ", _read_exact(f, 9, path, "chunk"))
    if op != _OP_CHUNK:
        raise ValueError(f"{where}: not a chunk record (opcode {op:#x})")
    _s, _e, usize, crc, compression, csize = _chunk_header(f, path)
    data = _read_exact(f, csize, path, where)
    records = _decompress(data, compression, usize, where)
    # lz4 frames carry their own content checksum (xxhash32), verified while decompressing:
    # the chunk CRC (zlib, ~0.5 ms an image) is computed only where that is absent.
    if crc and not _has_content_checksum(data, compression) and zlib.crc32(records) != crc:
        raise ValueError(f"{where}: CRC mismatch, the chunk is damaged")
    return records, len(records)


def _has_content_checksum(data: bytes, compression: str) -> bool:
    if compression != "lz4":
        return False
    try:
        return bool(lz4.frame.get_frame_info(data)["content_checksum"])
    except RuntimeError:
        return False


def _iter_records(buf, end: int):
    mv = memoryview(buf)
    pos = 0
    while pos + 9 <= end:
        op, length = struct.unpack_from("<BQ", mv, pos)
        pos += 9
        yield op, mv[pos : pos + length]
        pos += length


def _chunk_messages(f, offset: int, path: Path):
    """(channel id, log_time, message data) of every message in the chunk at ``offset``."""
    records, n = _chunk_records(f, offset, path)
    for op, rec in _iter_records(records, n):
        if op == _OP_MESSAGE:
            cid, _seq, log_time, _pub = struct.unpack_from("<HIQQ", rec, 0)
            yield cid, log_time, rec[22:]


def _index(path: Path):
    """(channel id -> topic, [(chunk offset, start, end, channel ids or None)], damage)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise ValueError(f"{path}: not an MCAP file (it does not start with the MCAP magic)")
        f.seek(0)
        summary = None
        try:
            summary = make_reader(f).get_summary()
        except Exception:  # a damaged footer or summary: McapError, struct.error, ...
            summary = None
        if summary is not None and summary.chunk_indexes:
            topics = {cid: ch.topic for cid, ch in summary.channels.items()}
            # the channels of a chunk, from its message indexes (None: not written, read it)
            chunks = [
                (ci.chunk_start_offset, ci.message_start_time, ci.message_end_time,
                 set(ci.message_index_offsets) or None)
                for ci in summary.chunk_indexes
            ]  # fmt: skip
            return topics, chunks, ""
        return _scan(f, path)


def _scan(f, path: Path):
    """Index a file without summary by reading its records in order, up to the first damage."""
    f.seek(0, io.SEEK_END)
    size = f.tell()
    f.seek(len(MAGIC))
    topics: dict[int, str] = {}
    chunks = []
    damage = f"{path.name} has no summary (the writer did not finish)"
    while True:
        offset = f.tell()
        head = f.read(9)
        if len(head) < 9:
            damage += f"; it ends at byte {offset}, inside a record"
            break
        op, length = struct.unpack("<BQ", head)
        if op in (_OP_DATA_END, _OP_FOOTER):
            break
        if offset + 9 + length > size:
            damage += f"; the record at byte {offset} is cut off"
            break
        if op == _OP_CHUNK:
            try:
                start, end = struct.unpack("<QQ", f.read(16))
                records, n = _chunk_records(f, offset, path)
            except ValueError as e:
                damage += f"; {e}"
                break
            ids = set()
            for rop, rec in _iter_records(records, n):
                if rop == _OP_CHANNEL:
                    # Channel: id u16, schema id u16, topic (u32 length + UTF-8), ...
                    cid, _schema, tlen = struct.unpack_from("<HHI", rec, 0)
                    topics[cid] = bytes(rec[8 : 8 + tlen]).decode("utf-8")
                elif rop == _OP_MESSAGE:
                    ids.add(struct.unpack_from("<H", rec, 0)[0])
            chunks.append((offset, start, end, ids))
        f.seek(offset + 9 + length)
    return topics, chunks, damage


# ------------------------------------------------------------------------------------ writer
class McapImageWriter:
    """Writes ``recording.mcap`` through foxglove-sdk (lz4 chunks of ~one image).

    ``write(t_ns, images, masks)`` once per frame, in increasing ``t_ns``; :meth:`close`
    writes the summary. Calibrations and the rig's poses go to ``/<cam>/calibration`` and
    ``/tf`` once, so Foxglove shows the cameras in 3-D. ``chunk_size`` is for tests.
    """

    def __init__(
        self,
        path: str | Path,
        rig,
        cameras: Sequence[str],
        T_world_base,
        *,
        compression: str = "lz4",
        chunk_size: int = CHUNK_SIZE,
    ):
        """``compression`` "lz4" (the default: fastest to decode) or "zstd" (~15 % smaller,
        ~2-3x slower to decode; benchmarks/io.py)."""
        import foxglove
        from foxglove import channels as fch
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        from pipeline.config import LoggingConfig
        from pipeline.logger.mcap import McapLogger

        self.path = Path(path)
        self._ctx = foxglove.Context()
        kinds = {"lz4": MCAPCompression.Lz4, "zstd": MCAPCompression.Zstd}
        if compression not in kinds:
            raise ValueError(f"compression must be 'lz4' or 'zstd', got {compression!r}")
        options = MCAPWriteOptions(
            compression=kinds[compression],
            profile="",
            chunk_size=chunk_size,
            compression_threads=0,
        )
        self._writer = foxglove.open_mcap(
            self.path, allow_overwrite=True, context=self._ctx, writer_options=options
        )
        self._writer.write_metadata(METADATA_NAME, {"format": IMAGES_FORMAT})
        # the run logger's calibration, /tf and /field messages, on this file's context
        self._log = McapLogger(None, LoggingConfig(image_scale=1.0), context=self._ctx)
        self._fch = fch
        self._rig = rig
        self.cameras = list(cameras)
        self._T_world_base = np.asarray(T_world_base, dtype=np.float64)
        self._channels: dict[str, object] = {}
        self._last_t: int | None = None
        self.frames = 0

    def _channel(self, topic: str):
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self._fch.RawImageChannel(topic, context=self._ctx)
        return ch

    def _raw(self, topic: str, t_ns: int, image: np.ndarray, frame_id: str) -> None:
        from foxglove import messages as fm

        from pipeline.logger.mcap import camera_frame

        enc = encoding_of(image)
        img = np.ascontiguousarray(image)
        if img.dtype.byteorder == ">":  # pragma: no cover - big-endian hosts only
            img = img.byteswap()
        h, w = img.shape[:2]
        msg = fm.RawImage(
            timestamp=fm.Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000),
            frame_id=camera_frame(frame_id),
            width=w,
            height=h,
            encoding=enc,
            step=w * img.itemsize * (img.shape[2] if img.ndim == 3 else 1),
            data=img.tobytes(),
        )
        self._channel(topic).log(msg, log_time=t_ns)

    def write(
        self,
        t_ns: int,
        images: Mapping[str, np.ndarray],
        masks: Mapping[str, np.ndarray] | None = None,
        *,
        frame: int | None = None,
        field_world_T=None,
    ) -> None:
        t = int(t_ns)
        if self._last_t is not None and t <= self._last_t:
            raise ValueError(f"image store: t_ns {t} does not increase (previous {self._last_t})")
        if self._last_t is None:
            for cam in self.cameras:
                self._log.camera(t, cam, self._rig.cameras[cam])
            self._log.transforms(t, {("world", "base"): self._T_world_base})
        self._last_t = t
        if field_world_T is not None and np.all(np.isfinite(field_world_T)):
            self._log.field(t, np.asarray(field_world_T, dtype=np.float64), index=frame)
        for cam, img in images.items():
            self._raw(image_topic(cam), t, np.asarray(img), cam)
        for cam, m in (masks or {}).items():
            self._raw(mask_topic(cam), t, np.asarray(m, dtype=bool).astype(np.uint8) * 255, cam)
        self.frames += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
