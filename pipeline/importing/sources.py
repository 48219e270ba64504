"""One camera's frames: a video file (PyAV / FFmpeg) or an image sequence (OpenCV).

Both give the frame times (int64 ns, time order) without decoding every image, the image
size, and the images in order as the recording folder stores them: mono, 8- or 16-bit.

* **Video**: times are the container's presentation time stamps, ``pts * time_base``, read
  by demuxing (no decoding). ``clock="first-frame"`` (default) counts from 0 s at the file's
  first frame; ``"container"`` keeps the container's own times (its start_time, e.g. an
  MPEG-TS clock or an MP4 edit list, included); ``"creation-time"`` adds the container's
  ``creation_time`` tag (UTC, as s since 1970), for field logs in Unix time. Images become
  mono as FFmpeg converts them (``ffmpeg -pix_fmt gray``: limited-range luma is expanded to
  0-255 unless the stream says full range, as MJPEG does); streams of more than 8 bits per
  component stay 16-bit (``gray16le``).
* **Images**: PNG, TIFF, JPEG, BMP (anything ``cv2.imread`` reads), 8- or 16-bit, read
  unchanged; colour is converted to grey (``COLOR_BGR2GRAY``, the luma weights), a raw Bayer
  mosaic is demosaiced to grey (``COLOR_Bayer..2GRAY``). Images are the only input of
  the segmentation stage, which takes grey or BGR but reduces BGR to one value per pixel
  anyway (the largest channel difference to the background; grey for its no-background
  fallback), so grey loses little and stores a third of the bytes.
"""

from __future__ import annotations

import datetime as _dt
import glob as _glob
import re
from collections.abc import Iterator, Sequence
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np

from pipeline.importing.fieldlog import is_value, read_table, time_unit_ns, to_ns

VIDEO_CLOCKS = ("first-frame", "container", "creation-time")
# Bayer patterns named as GenICam does (BayerRG8: the first row starts R, G; 2x2 tile RGGB).
# OpenCV names its codes by the second row's tile, hence the swap (checked in the tests by
# demosaicing a mosaic made from a known colour image).
BAYER_CODES = {
    "RG": cv2.COLOR_BayerBG2GRAY,
    "BG": cv2.COLOR_BayerRG2GRAY,
    "GR": cv2.COLOR_BayerGB2GRAY,
    "GB": cv2.COLOR_BayerGR2GRAY,
}
IMAGE_SUFFIXES = {".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp"}


def to_mono(image: np.ndarray, bayer: str | None, what: str) -> np.ndarray:
    """The image as the recording stores it: H x W, uint8 or uint16."""
    img = np.asarray(image)
    if img.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"{what}: images must be 8- or 16-bit integers, got {img.dtype}")
    if bayer is not None:
        if img.ndim == 3 and img.shape[2] == 1:
            img = img[:, :, 0]
        if img.ndim != 2:
            raise ValueError(
                f"{what}: --bayer needs a single-channel raw mosaic, got shape {img.shape}"
            )
        return cv2.cvtColor(img, BAYER_CODES[bayer])
    if img.ndim == 2:
        return img
    if img.ndim == 3 and img.shape[2] == 1:
        return img[:, :, 0]
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.ndim == 3 and img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)
    raise ValueError(f"{what}: unsupported image shape {img.shape}")


class VideoCamera:
    """One video file of one camera."""

    kind = "video"

    def __init__(self, camera: str, path, clock: str = "first-frame"):
        import av

        if clock not in VIDEO_CLOCKS:
            raise ValueError(
                f"--video-clock must be one of {', '.join(VIDEO_CLOCKS)}, got {clock!r}"
            )
        self.camera, self.path, self.clock = camera, Path(path), clock
        if not self.path.is_file():
            raise FileNotFoundError(f"camera {camera!r}: video not found: {self.path}")
        try:
            container = av.open(str(self.path))
        except av.error.FFmpegError as e:
            raise ValueError(
                f"camera {camera!r}: {self.path}: not a video FFmpeg reads ({e})"
            ) from None
        with container:
            if not container.streams.video:
                raise ValueError(f"camera {camera!r}: {self.path} has no video stream")
            stream = container.streams.video[0]
            cc = stream.codec_context
            self.width, self.height = int(cc.width), int(cc.height)
            self.codec = cc.name
            self.pix_fmt = cc.pix_fmt
            self.container_format = container.format.name
            tb = stream.time_base
            if tb is None:
                raise ValueError(f"camera {camera!r}: {self.path}: the stream has no time base")
            self.time_base = Fraction(tb.numerator, tb.denominator)
            pts = []
            try:
                for packet in container.demux(stream):
                    if packet.size == 0:  # the demuxer's flush packet
                        continue
                    if packet.pts is None:
                        raise ValueError(
                            f"camera {camera!r}: {self.path}: a packet without a time stamp "
                            f"(pts); remux it (ffmpeg -i IN -c copy OUT.mkv) to give it times"
                        )
                    pts.append(int(packet.pts))
            except av.error.FFmpegError as e:
                raise ValueError(f"camera {camera!r}: {self.path}: unreadable ({e})") from None
            created = container.metadata.get("creation_time") or stream.metadata.get(
                "creation_time"
            )
        if not pts:
            raise ValueError(f"camera {camera!r}: {self.path} holds no frames")
        pts_sorted = sorted(pts)
        if len(set(pts_sorted)) != len(pts_sorted):
            raise ValueError(f"camera {camera!r}: {self.path}: two frames share a time stamp")
        self._pts = np.asarray(pts_sorted, np.int64)
        self._index_of_pts = {p: k for k, p in enumerate(pts_sorted)}
        ns = [round(Fraction(p) * self.time_base * 10**9) for p in pts_sorted]
        if clock == "first-frame":
            origin = ns[0]
        elif clock == "container":
            origin = 0
        else:
            if not created:
                raise ValueError(
                    f"camera {camera!r}: {self.path} has no creation_time tag "
                    f"(--video-clock creation-time needs one)"
                )
            try:
                when = _dt.datetime.fromisoformat(str(created).replace("Z", "+00:00"))
            except ValueError:
                raise ValueError(
                    f"camera {camera!r}: {self.path}: creation_time {created!r} is not ISO 8601"
                ) from None
            if when.tzinfo is None:
                when = when.replace(tzinfo=_dt.UTC)
            epoch = _dt.datetime(1970, 1, 1, tzinfo=_dt.UTC)
            origin = ns[0] - ((when - epoch) // _dt.timedelta(microseconds=1)) * 1000
        self.creation_time = None if not created else str(created)
        self.times_ns = np.asarray(ns, np.int64) - origin

    def __len__(self) -> int:
        return int(self.times_ns.size)

    def describe(self) -> dict:
        return {
            "video": str(self.path.resolve()),
            "container": self.container_format,
            "codec": self.codec,
            "pix_fmt": self.pix_fmt,
            "clock": self.clock,
            "creation_time": self.creation_time,
            "frames": len(self),
        }

    def images(self, indices: Sequence[int]) -> Iterator[tuple[int, np.ndarray]]:
        """(index, image) for the wanted frame indices (increasing), decoding in one pass."""
        import av

        wanted = list(indices)
        if not wanted:
            return
        what = f"camera {self.camera!r}: {self.path}"
        k = 0
        with av.open(str(self.path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"  # frame threads: decoding is the import's slow part
            try:
                for frame in container.decode(stream):
                    if frame.pts is None:
                        raise ValueError(f"{what}: a decoded frame has no time stamp")
                    idx = self._index_of_pts.get(int(frame.pts))
                    if idx is None:
                        continue
                    if idx > wanted[k]:
                        raise ValueError(
                            f"{what}: frame {wanted[k]} (t = {self.times_ns[wanted[k]] / 1e9:.6f} s) "
                            f"could not be decoded"
                        )
                    if idx < wanted[k]:
                        continue
                    yield idx, self._mono(frame, f"{what}: frame {idx}")
                    k += 1
                    if k == len(wanted):
                        return
            except av.error.FFmpegError as e:
                raise ValueError(f"{what}: decoding failed near frame {wanted[k]}: {e}") from None
        raise ValueError(
            f"{what}: frame {wanted[k]} (t = {self.times_ns[wanted[k]] / 1e9:.6f} s) "
            f"could not be decoded (the file ends before it)"
        )

    @staticmethod
    def _mono(frame, what: str) -> np.ndarray:
        deep = any(c.bits > 8 for c in frame.format.components)
        img = frame.to_ndarray(format="gray16le" if deep else "gray")
        if img.ndim == 3:
            img = img[:, :, 0]
        return np.ascontiguousarray(img)


def _natural_key(path: Path) -> list:
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", path.name)]


class ImageCamera:
    """A sequence of image files of one camera; times from a CSV, the names, or a rate."""

    kind = "images"

    def __init__(
        self,
        camera: str,
        pattern: str,
        *,
        times_csv=None,
        name_pattern: str | None = None,
        fps: float | None = None,
        time_unit: str = "s",
        bayer: str | None = None,
    ):
        self.camera, self.pattern, self.bayer = camera, pattern, bayer
        if bayer is not None and bayer not in BAYER_CODES:
            raise ValueError(
                f"--bayer {camera}={bayer}: the pattern must be one of {', '.join(BAYER_CODES)}"
            )
        files = [Path(p) for p in _glob.glob(pattern, recursive=True)]
        files = [p for p in files if p.is_file()]
        if not files:
            raise ValueError(f"camera {camera!r}: no file matches {pattern!r}")
        odd = [p for p in files if p.suffix.lower() not in IMAGE_SUFFIXES]
        if odd:
            raise ValueError(
                f"camera {camera!r}: {odd[0]} is not an image this importer reads "
                f"({', '.join(sorted(IMAGE_SUFFIXES))}); narrow the pattern {pattern!r}"
            )
        files.sort(key=_natural_key)
        unit_ns = time_unit_ns(time_unit, "--image-time-unit")
        if times_csv is not None:
            t, self.time_source = self._times_from_csv(files, Path(times_csv), unit_ns)
        elif name_pattern is not None:
            t, self.time_source = self._times_from_names(files, name_pattern, fps, unit_ns)
        elif fps is not None:
            if not fps > 0:
                raise ValueError(f"--fps must be > 0, got {fps}")
            t = [round(k * 1e9 / fps) for k in range(len(files))]
            self.time_source = f"{fps} frames/s in name order"
        else:
            raise ValueError(
                f"camera {camera!r}: image times are unknown: give --times {camera}=CSV, "
                f"--name-pattern REGEX or --fps F"
            )
        order = sorted(range(len(files)), key=lambda k: t[k])
        self.files = [files[k] for k in order]
        self.times_ns = np.asarray([t[k] for k in order], np.int64)
        same = np.flatnonzero(np.diff(self.times_ns) == 0)
        if same.size:
            a, b = self.files[same[0]], self.files[same[0] + 1]
            raise ValueError(f"camera {camera!r}: {a.name} and {b.name} have the same time")
        first = self._read(0)
        self.height, self.width = first.shape[:2]
        self.dtype = first.dtype

    @staticmethod
    def _times_from_csv(files: list[Path], path: Path, unit_ns: int):
        # file names are text: the header is a first row without any number
        header, rows = read_table(path, lambda cells: not any(is_value(c) for c in cells))
        fcol, tcol = (0, 1) if len(rows[0][1]) < 2 or is_value(rows[0][1][1]) else (1, 0)
        if header is not None:
            low = [h.lower() for h in header]
            fcol = next(
                (i for i, h in enumerate(low) if h in ("file", "filename", "name", "image")), 0
            )
            tcol = next((i for i, h in enumerate(low) if h in ("t", "time", "timestamp")), 1 - fcol)
        times = {}
        for line, cells in rows:
            if len(cells) <= max(fcol, tcol):
                raise ValueError(f"{path}:{line}: needs a file and a time")
            try:
                times[Path(cells[fcol]).name] = to_ns(cells[tcol], unit_ns)
            except ValueError as e:
                raise ValueError(f"{path}:{line}: time: {e}") from None
        missing = [p.name for p in files if p.name not in times]
        if missing:
            raise ValueError(
                f"{path}: no time for {len(missing)} of the images, e.g. {missing[0]!r}"
            )
        return [times[p.name] for p in files], f"times from {path}"

    @staticmethod
    def _times_from_names(files: list[Path], regex: str, fps: float | None, unit_ns: int):
        try:
            rx = re.compile(regex)
        except re.error as e:
            raise ValueError(f"--name-pattern {regex!r}: {e}") from None
        groups = set(rx.groupindex)
        if "t" not in groups and "frame" not in groups:
            raise ValueError(
                f"--name-pattern {regex!r} needs a named group (?P<t>...) (a time in "
                f"--image-time-unit) or (?P<frame>...) (a frame number, with --fps)"
            )
        if "t" not in groups and not (fps and fps > 0):
            raise ValueError(f"--name-pattern {regex!r} gives frame numbers: add --fps")
        t = []
        for p in files:
            m = rx.search(p.name)
            if m is None:
                raise ValueError(f"{p}: the name does not match --name-pattern {regex!r}")
            try:
                if "t" in groups:
                    t.append(to_ns(m.group("t"), unit_ns))
                else:
                    t.append(round(int(m.group("frame")) * 1e9 / fps))
            except ValueError as e:
                raise ValueError(f"{p}: --name-pattern: {e}") from None
        return t, f"times from the names ({regex})"

    def _read(self, k: int) -> np.ndarray:
        p = self.files[k]
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f"camera {self.camera!r}: image unreadable: {p}")
        return to_mono(img, self.bayer, f"camera {self.camera!r}: {p}")

    def __len__(self) -> int:
        return int(self.times_ns.size)

    def describe(self) -> dict:
        return {
            "images": self.pattern,
            "files": len(self),
            "first": str(self.files[0].resolve()),
            "bit_depth": 16 if self.dtype == np.uint16 else 8,
            "bayer": self.bayer,
            "times": self.time_source,
            "frames": len(self),
        }

    def images(self, indices: Sequence[int]) -> Iterator[tuple[int, np.ndarray]]:
        for k in indices:
            img = self._read(int(k))
            if img.dtype != self.dtype:
                raise ValueError(
                    f"camera {self.camera!r}: {self.files[k]} is {img.dtype}, the first image "
                    f"{self.dtype}: a sequence must keep one bit depth"
                )
            yield int(k), img


def read_background(camera: str, path, bayer: str | None) -> np.ndarray:
    """A camera's catheter-free image (any image file or the first frame of a video)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"camera {camera!r}: background not found: {path}")
    if path.suffix.lower() in IMAGE_SUFFIXES:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f"camera {camera!r}: background unreadable: {path}")
        return to_mono(img, bayer, f"camera {camera!r}: background {path}")
    video = VideoCamera(camera, path)
    return next(video.images([0]))[1]
