"""Frames of one camera from a video file (PyAV) or a folder of images, with one reading interface.

``open_frames(path, fps)`` gives a ``VideoReader`` for a file (mp4, avi, mov, mkv, anything FFmpeg reads) and an
``ImageFolderReader`` for a folder (``images/<camera>/000000.png``, ``frame_0001.jpg``, ...). Both have
``path``, ``n_frames`` (T), ``fps``, ``width`` (W), ``height`` (H), ``read(t) -> (H, W, 3) uint8 RGB``, ``close()``
and work as context managers. ``check_synchronised`` checks that the cameras of a recording agree on T and fps.

A video is indexed once at open by demuxing its packets (no decoding): that gives the exact frame count, the
presentation timestamp (pts) of every frame and the keyframes. A decoded frame is identified by its pts, so
streams whose first pts is not 0, with B-frames or a variable rate are read correctly. Reading forwards continues
the open decoder; reading backwards or past the next keyframe seeks to the last keyframe at or before t and
decodes forwards, so random access gives bit-identical frames to a sequential decode.

Every problem with the input is one ``InputError`` naming the file and the field, raised at open where it can be
seen without decoding (not a video, no video stream, no frames, a truncated file, a gap in the image numbering,
images of different sizes) and otherwise when the frame is read; a failed open leaves nothing open.
"""

from __future__ import annotations

import bisect
import math
import operator
import os
import re
import threading
from collections import Counter, OrderedDict
from pathlib import Path
from typing import Iterator, Sequence

import av
import numpy as np
from PIL import Image

from torchtrack.core import InputError

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
FPS_RTOL = 1e-3
RECENT_FRAMES = 4          # decoded frames a VideoReader keeps (YUV), so slightly out-of-order reads never seek
_LAST_NUMBER = re.compile(r"(\d+)(?!.*\d)")
_8BIT_MODES = {"1", "L", "LA", "P", "PA", "RGB", "RGBA", "RGBX", "CMYK", "YCbCr"}


class _Frames:
    """What the two readers share: ``len``, the context manager and the index check of ``read``."""

    path: Path
    n_frames: int

    def __len__(self) -> int:
        return self.n_frames

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _checked_index(self, t) -> int:
        """``t`` as an int in [0, n_frames); IndexError otherwise."""
        t = operator.index(t)
        if not 0 <= t < self.n_frames:
            raise IndexError(f"{self.path}: frame {t} out of range [0, {self.n_frames})")
        return t

    def _closed_error(self) -> ValueError:
        return ValueError(f"{self.path}: read from a closed {type(self).__name__}")


class VideoReader(_Frames):
    """Random access to the frames of one video file.

    Attributes: ``path`` (Path), ``n_frames`` (T), ``fps`` (float, the stream's average rate), ``width`` (W),
    ``height`` (H), ``rotation`` (degrees counter-clockwise: 0, 90, 180 or −90). ``read(t)`` → (H, W, 3) uint8
    RGB of frame t, 0 ≤ t < T. A video that asks to be shown rotated (phones store portrait video so) is read
    upright, as OpenCV and players show it: W and H are the displayed size. Decoding is serialised by a lock, so
    one reader may be used from a prefetching thread and the main thread; the last ``RECENT_FRAMES`` decoded
    frames are kept, so prefetching threads that ask for t+2 before t+1 do not make it seek back.
    ``seeks`` counts the seeks so far (a diagnostic).

    Args:
        path: the video file.
        threads: decoder threads; 0 lets FFmpeg choose (all cores), 1 decodes on the calling thread only.
    Raises: InputError naming the file and the field (see the module docstring).
    """

    def __init__(self, path: str | os.PathLike, threads: int = 0):
        self.path = Path(path)
        src = str(self.path)
        if not self.path.is_file():
            raise InputError(src, None, "video file not found")
        try:
            container = av.open(src)
        except (av.FFmpegError, OSError, UnicodeDecodeError) as e:
            raise InputError(src, None, f"not a readable video file ({_reason(e)}): not a video, or a "
                                        f"damaged or truncated one") from None
        self._container = container
        self._lock = threading.Lock()
        self._frames: Iterator[av.VideoFrame] | None = None    # the open decoder's output
        self._next: int | None = None                          # index of the frame it yields next, if known
        self._last: tuple[int, np.ndarray] | None = None       # the last frame read
        self._recent: OrderedDict[int, av.VideoFrame] = OrderedDict()    # the last frames decoded
        self._closed = False
        self.seeks = 0
        try:
            self._open(threads)
            first = self._decode_frame(0)                      # a file whose frames cannot be decoded fails here
            self.rotation = _rotation(first, src)
            if self.rotation in (90, -90):
                self.width, self.height = self.height, self.width
            self._last = (0, self._to_rgb(first, 0))
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ access
    def read(self, t: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB image of frame ``t`` (0-based); IndexError if t is out of range."""
        t = self._checked_index(t)
        with self._lock:
            if self._closed:
                raise self._closed_error()
            if self._last is None or self._last[0] != t:
                self._last = (t, self._to_rgb(self._decode_frame(t), t))
            return self._last[1].copy()

    def close(self) -> None:
        """Close the file (idempotent)."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._frames = self._last = None
                self._recent.clear()
                self._container.close()

    def __repr__(self) -> str:
        return (f"VideoReader({str(self.path)!r}, n_frames={self.n_frames}, fps={self.fps:g}, "
                f"size={self.width}×{self.height})")

    # ------------------------------------------------------------------ opening
    def _open(self, threads: int) -> None:
        src, container = str(self.path), self._container
        if not container.streams.video:
            kinds = ", ".join(sorted({s.type for s in container.streams}))
            held = f"it holds {kinds} only" if kinds else "it holds no streams at all: an empty recording?"
            raise InputError(src, "video stream", f"the file has no video stream ({held})")
        stream = self._stream = container.streams.video[0]
        ctx = stream.codec_context
        if ctx is None:
            raise InputError(src, "codec", "FFmpeg has no decoder for this video's codec")
        if threads != 1:
            ctx.thread_type = "AUTO"
        ctx.thread_count = max(0, int(threads))
        self.width, self.height = self._coded = int(ctx.width), int(ctx.height)
        if self.width <= 0 or self.height <= 0:
            raise InputError(src, "size", f"the video stream has no frame size ({self.width}×{self.height})")

        # Index: every frame's pts and the keyframes, by demuxing (cheap: no decoding).
        stamps, keys, damaged = [], [], None
        try:
            for packet in container.demux(stream):
                if packet.size == 0:                               # the demuxer's end-of-stream marker
                    continue
                ts = packet.pts if packet.pts is not None else packet.dts
                if ts is None:
                    raise InputError(src, "timestamps", f"frame {len(stamps)} has no timestamp")
                if packet.is_corrupt and damaged is None:
                    damaged = ts
                stamps.append(ts)
                if packet.is_keyframe:
                    keys.append(ts)
        except av.FFmpegError as e:
            raise InputError(src, "frames", f"unreadable after {len(stamps)} frames ({_reason(e)}): the file "
                                            f"is damaged or truncated") from None
        n = len(stamps)
        if n == 0:
            listed = f" (its index lists {stream.frames}: the file is truncated)" if stream.frames else ""
            raise InputError(src, "frames", f"the video has no frames{listed}")
        self._pts = sorted(stamps)                                 # display order
        if len(set(self._pts)) != n:
            dup = next(a for a, b in zip(self._pts, self._pts[1:]) if a == b)
            raise InputError(src, "timestamps", f"two frames share the timestamp {dup} (time base "
                                                f"{stream.time_base}): the file is damaged")
        self._index = {ts: i for i, ts in enumerate(self._pts)}
        if stream.frames > n and container.format.name.startswith("mov"):   # mp4/mov: the sample table is exact
            raise InputError(src, "frames", f"the file's index lists {stream.frames} frames but only {n} are "
                                            f"in it: the file is truncated")
        if damaged is not None:
            raise InputError(src, f"frame {self._index[damaged]}",
                             f"damaged or incomplete data (of {n} frames): the file is damaged or truncated")
        self.n_frames = n
        self._keys = sorted(self._index[ts] for ts in keys) or [0]
        if self._keys[0] != 0:                                     # decoding must be able to start somewhere
            self._keys.insert(0, 0)

        rate = stream.average_rate or stream.guessed_rate or stream.base_rate
        if rate and float(rate) > 0:
            self.fps = float(rate)
        elif n > 1 and self._pts[-1] > self._pts[0]:
            self.fps = (n - 1) / float((self._pts[-1] - self._pts[0]) * stream.time_base)
        else:
            raise InputError(src, "fps", "the video gives no frame rate")
        self._time_base = stream.time_base

    # ------------------------------------------------------------------ decoding
    def _decode_frame(self, t: int) -> av.VideoFrame:
        """Decoded frame t: continue the open decoder when no keyframe lies in between, else seek. Called with
        the lock held."""
        if t in self._recent:
            return self._recent[t]
        key = self._keys[bisect.bisect_right(self._keys, t) - 1]            # last keyframe ≤ t
        if self._frames is None or self._next is None or not key <= self._next <= t:
            self._seek(key)
        for attempt in range(2):
            frame, i = self._decode_until(t)
            if i == t:
                return frame
            if attempt == 0:
                self._seek(0)                   # landed past t (or t never came out): start over from frame 0
        raise InputError(str(self.path), f"frame {t}", f"the decoder skips this frame (it goes on with frame {i}): "
                                                       f"the file is damaged")

    def _seek(self, key: int) -> None:
        self._container.seek(int(self._pts[key]), stream=self._stream, backward=True, any_frame=False)
        self._frames, self._next = self._container.decode(self._stream), None
        self.seeks += 1

    def _decode_until(self, t: int) -> tuple[av.VideoFrame, int]:
        """Decode until frame t or a later one comes out; (frame, its index)."""
        src = str(self.path)
        while True:
            try:
                frame = next(self._frames)
            except StopIteration:
                self._frames = None
                raise InputError(src, f"frame {t}", f"the video stops before frame {t} although its index lists "
                                                    f"{self.n_frames} frames: the file is damaged") from None
            except av.FFmpegError as e:
                self._frames = None
                raise InputError(src, f"frame {t}", f"cannot decode ({_reason(e)}): the file is damaged") from None
            i = self._frame_index(frame)
            if i is None:
                continue
            self._next = i + 1
            self._recent[i] = frame
            self._recent.move_to_end(i)
            while len(self._recent) > RECENT_FRAMES:
                self._recent.popitem(last=False)
            if i >= t:
                return frame, i

    def _frame_index(self, frame: av.VideoFrame) -> int | None:
        """Index of a decoded frame from its timestamp (the packet table; else time base and fps)."""
        stamps = [ts for ts in (frame.pts, frame.best_effort_timestamp) if ts is not None]
        for ts in stamps:
            if ts in self._index:
                return self._index[ts]
        if not stamps:
            return self._next
        return round(float((stamps[0] - self._pts[0]) * self._time_base) * self.fps)

    def _to_rgb(self, frame: av.VideoFrame, t: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB, upright."""
        if (frame.width, frame.height) != self._coded:
            raise InputError(str(self.path), f"frame {t}", f"frame is {frame.width}×{frame.height} but the video "
                                                           f"is {self._coded[0]}×{self._coded[1]}")
        rgb = frame.to_ndarray(format="rgb24")
        return np.ascontiguousarray(np.rot90(rgb, self.rotation // 90)) if self.rotation else rgb


class ImageFolderReader(_Frames):
    """The frames of one camera as a folder of images, with the ``VideoReader`` interface.

    Files: png, jpg, jpeg, bmp, tif or tiff, 8-bit, ordered by the last number in their name (``000000.png``,
    ``frame_0001.jpg``, ``img7.png`` ... natural order); the numbers must be consecutive (any start). Other files
    and hidden files are ignored. Every header is checked at open (same size, 8-bit) without decoding.

    Attributes: ``path`` (the folder), ``files`` (T Paths, in frame order), ``n_frames`` (T), ``fps`` (given),
    ``width`` (W), ``height`` (H). ``read(t)`` → (H, W, 3) uint8 RGB (grey, palette, alpha converted).
    """

    def __init__(self, path: str | os.PathLike, fps: float):
        self.path = Path(path)
        src = str(self.path)
        if not self.path.is_dir():
            raise InputError(src, None, "image folder not found")
        self.fps = _check_fps(fps, src)
        numbered: dict[int, Path] = {}
        for name in sorted(os.listdir(self.path)):
            file = self.path / name
            if name.startswith(".") or file.suffix.lower() not in IMAGE_SUFFIXES or not file.is_file():
                continue
            m = _LAST_NUMBER.search(file.stem)
            if m is None:
                raise InputError(str(file), "frame number", "the name has no frame number, so its place in the "
                                                            "sequence is unknown")
            k = int(m.group(1))
            if k in numbered:
                raise InputError(str(file), "frame number", f"frame number {k} is also used by "
                                                            f"{numbered[k].name}")
            numbered[k] = file
        if not numbered:
            raise InputError(src, None, f"no frames (expected images such as 000000.png or frame_0001.jpg; "
                                        f"formats: {', '.join(s[1:] for s in IMAGE_SUFFIXES)})")
        numbers = sorted(numbered)
        for a, b in zip(numbers, numbers[1:]):
            if b != a + 1:
                missing = f"frame {a + 1} is" if b == a + 2 else f"frames {a + 1}…{b - 1} are"
                raise InputError(str(numbered[b]), "frame number", f"the numbering jumps from "
                                                                   f"{numbered[a].name} to {numbered[b].name}: "
                                                                   f"{missing} missing")
        self.files = [numbered[k] for k in numbers]
        self.n_frames = len(self.files)
        self.width, self.height = _image_header(self.files[0])
        for file in self.files[1:]:
            size = _image_header(file)
            if size != (self.width, self.height):
                raise InputError(str(file), "size", f"frame is {size[0]}×{size[1]} but {self.files[0].name} is "
                                                    f"{self.width}×{self.height}")
        self._closed = False

    def read(self, t: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB image of frame ``t`` (0-based: the first file is frame 0)."""
        t = self._checked_index(t)
        if self._closed:
            raise self._closed_error()
        file = self.files[t]
        try:
            with Image.open(file) as im:
                im.load()
                if im.size != (self.width, self.height):
                    raise InputError(str(file), "size", f"frame is {im.size[0]}×{im.size[1]} but "
                                                        f"{self.files[0].name} is {self.width}×{self.height}")
                return np.array(im if im.mode == "RGB" else im.convert("RGB"))
        except InputError:
            raise
        except (OSError, SyntaxError, ValueError) as e:        # PIL's errors for truncated / corrupt data
            raise InputError(str(file), None, f"unreadable image: {e}") from None

    def close(self) -> None:
        self._closed = True

    def __repr__(self) -> str:
        return (f"ImageFolderReader({str(self.path)!r}, n_frames={self.n_frames}, fps={self.fps:g}, "
                f"size={self.width}×{self.height})")


FrameReader = VideoReader | ImageFolderReader


def open_frames(path: str | os.PathLike, fps: float | None = None, threads: int = 0) -> FrameReader:
    """A ``VideoReader`` for a file, an ``ImageFolderReader`` for a folder.

    Args:
        path: a video file or a folder of frames.
        fps: the frame rate. Required for a folder (images carry none). For a video, None takes the file's
            rate; a number is checked against it (relative tolerance 1e-3).
        threads: decoder threads of a video (see ``VideoReader``).
    Raises: InputError naming the file and the field.
    """
    path = Path(path)
    src = str(path)
    if path.is_dir():
        if fps is None:
            raise InputError(src, "fps", "an image folder has no frame rate: give fps")
        return ImageFolderReader(path, fps)
    if not path.is_file():
        raise InputError(src, None, "no such video file or image folder")
    reader = VideoReader(path, threads=threads)
    if fps is not None:
        expected = _check_fps(fps, src)
        if not _same_rate(reader.fps, expected):
            reader.close()
            raise InputError(src, "fps", f"the video runs at {reader.fps:g} fps but {expected:g} fps is expected")
    return reader


def check_synchronised(readers: Sequence[FrameReader], names: Sequence[str] | None = None) -> tuple[int, float]:
    """Check that all cameras have the same frame count and frame rate (relative tolerance 1e-3).

    The value most readers share is taken as right (the first reader's on a tie), so the error names the odd
    one out, e.g. ``cam03.mp4: frame count: cam03.mp4 has 98 frames, cam01.mp4 has 100``.

    Args:
        readers: C readers (``VideoReader`` / ``ImageFolderReader``).
        names: C camera names for the messages (default: the file names).
    Returns: (n_frames, fps) of the first reader.
    Raises: InputError with the offending reader's path as the source.
    """
    if not readers:
        raise ValueError("check_synchronised needs at least one reader")
    if names is not None and len(names) != len(readers):
        raise ValueError(f"{len(names)} names for {len(readers)} readers")

    def label(i: int) -> str:
        file = readers[i].path.name
        return file if names is None or names[i] in (file, readers[i].path.stem) else f"{names[i]} ({file})"

    counts = [r.n_frames for r in readers]
    most = Counter(counts).most_common(1)[0][1]
    ref = next(i for i, c in enumerate(counts) if counts.count(c) == most)
    bad = next((i for i, c in enumerate(counts) if c != counts[ref]), None)
    if bad is not None:
        raise InputError(str(readers[bad].path), "frame count",
                         f"{label(bad)} has {counts[bad]} frames, {label(ref)} has {counts[ref]}: the cameras "
                         f"must be synchronised recordings of the same length")
    rates = [float(r.fps) for r in readers]
    agree = [sum(_same_rate(a, b) for b in rates) for a in rates]
    ref = agree.index(max(agree))
    bad = next((i for i, a in enumerate(rates) if not _same_rate(a, rates[ref])), None)
    if bad is not None:
        raise InputError(str(readers[bad].path), "fps",
                         f"{label(bad)} runs at {rates[bad]:g} fps, {label(ref)} at {rates[ref]:g} fps: the cameras "
                         f"must be synchronised recordings at the same rate")
    return counts[0], rates[0]


# ---------------------------------------------------------------------- helpers
def _same_rate(a: float, b: float) -> bool:
    return abs(a - b) <= FPS_RTOL * max(abs(a), abs(b))


def _check_fps(fps, src: str) -> float:
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
        raise InputError(src, "fps", f"expected a positive frame rate, got {fps!r}")
    return float(fps)


def _image_header(file: Path) -> tuple[int, int]:
    """(width, height) of an image from its header (no decoding); InputError unless a readable 8-bit image."""
    try:
        with Image.open(file) as im:
            size, mode = im.size, im.mode
    except (OSError, SyntaxError, ValueError) as e:
        raise InputError(str(file), None, f"unreadable image: {e}") from None
    if mode not in _8BIT_MODES:
        raise InputError(str(file), "bit depth", f"expected an 8-bit image, got PIL mode {mode!r}")
    return size


def _rotation(frame: av.VideoFrame, src: str) -> int:
    """The display rotation of a video (degrees counter-clockwise, 0/90/180/−90), from its first frame."""
    degrees = round(frame.rotation or 0)
    degrees = 180 if degrees == -180 else degrees
    if degrees not in (0, 90, 180, -90):
        raise InputError(src, "rotation", f"the video asks to be shown rotated by {degrees}°; only multiples of "
                                          f"90° are supported")
    return degrees


def _reason(e: Exception) -> str:
    return getattr(e, "strerror", None) or str(e)
