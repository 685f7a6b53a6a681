import os
import threading
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
from PIL import Image

from torchtrack.core import InputError
from torchtrack.data.video import ImageFolderReader, VideoReader, check_synchronised, open_frames
from inputs import remux

VIDEOS = Path(__file__).resolve().parents[1] / "examples" / "pose2sim_demo" / "videos"
CAMS = ["cam01", "cam02", "cam03", "cam04"]
WIDTH = {"cam01": 1080, "cam02": 1080, "cam03": 1088, "cam04": 1088}      # all 1920 high (portrait)


def video(cam):
    return VIDEOS / f"{cam}.mp4"


def expect_error(source, field, *words, call=None, **kw):
    """Run ``call(source, **kw)`` (default: open_frames) and check the InputError's source, field, message."""
    with pytest.raises(InputError) as ei:
        (call or open_frames)(source, **kw)
    e = ei.value
    assert e.source == str(source) and e.field == field, str(e)
    for w in words:
        assert w in e.problem, str(e)
    return e


# ---------------------------------------------------------------------- synthetic videos
def pattern(t, w=64, h=48):
    """Frame t of a synthetic video: grey level 8t, one red quadrant (tells the frame and the orientation)."""
    img = np.full((h, w, 3), 8 * t, np.uint8)
    img[: h // 2, : w // 2] = (255, 0, 0)
    return img


def write_video(path, codec="libx264", n=30, rate=30, first_pts=0, x264=None, b_frames=0, rotation=None):
    """Encode ``n`` pattern frames at a high bit rate; frame t gets pts ``first_pts + t`` (in 1/rate)."""
    with av.open(str(path), "w") as out:
        s = out.add_stream(codec, rate=rate)
        s.width, s.height, s.pix_fmt, s.bit_rate = 64, 48, "yuv420p", 4_000_000
        if b_frames:
            s.codec_context.max_b_frames = b_frames
        if x264:
            s.codec_context.options = {"x264-params": x264}
        if rotation is not None:
            s.set_display_rotation(rotation)
        for t in range(n):
            frame = av.VideoFrame.from_ndarray(pattern(t), format="rgb24")
            frame.pts = first_pts + t
            for p in s.encode(frame):
                out.mux(p)
        for p in s.encode():
            out.mux(p)
    return path


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    """Small videos with awkward timing: mkv (pts from 1.67 s, B-frames, a keyframe every 5 frames, no frame count
    in the header), avi (mpeg4, B-frames), mov (pts from 7)."""
    d = tmp_path_factory.mktemp("synth")
    return {
        "mkv": write_video(d / "a.mkv", first_pts=50, x264="keyint=5:min-keyint=5:scenecut=0:bframes=2"),
        "avi": write_video(d / "b.avi", codec="mpeg4", b_frames=2),
        "mov": write_video(d / "c.mov", first_pts=7, x264="keyint=8:bframes=3"),
    }


@pytest.fixture(scope="module")
def cut(tmp_path_factory):
    """Copies of the demo made here: cam02's first 50 frames, and cam02 slowed down to 30 fps."""
    d = tmp_path_factory.mktemp("cut")
    return {"half": remux(video("cam02"), d / "half.mp4", n_frames=50),
            "slow": remux(video("cam02"), d / "slow.mp4", slow_down=2)}


# ---------------------------------------------------------------------- the demo recording
@pytest.mark.parametrize("cam", CAMS)
def test_demo_video_properties(cam):
    with VideoReader(video(cam)) as r:
        assert (r.n_frames, r.fps, r.width, r.height, r.rotation) == (100, 60.0, WIDTH[cam], 1920, 0)
        assert len(r) == 100 and r.path == video(cam)
        img = r.read(0)
        assert img.shape == (1920, WIDTH[cam], 3) and img.dtype == np.uint8 and img.flags["C_CONTIGUOUS"]
        assert img.std() > 10                                          # a real picture, not a blank frame


@pytest.mark.parametrize("cam", CAMS)
def test_demo_frames_equal_opencv_decode(cam):
    """Frames 0, 1, 50, 99 against an independent decode (cv2.VideoCapture, BGR → RGB). Both libraries convert
    YUV → RGB with FFmpeg's swscale and its defaults: measured difference 0 on all four videos (bit-identical).
    The bound below allows one grey level on a few pixels, should the two FFmpeg builds round differently."""
    wanted = [0, 1, 50, 99]
    cap = cv2.VideoCapture(str(video(cam)))
    expected = {}
    for t in range(100):
        ok, bgr = cap.read()
        assert ok, f"cv2 stopped at frame {t}"
        if t in wanted:
            expected[t] = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    cap.release()
    with VideoReader(video(cam)) as r:
        for t in wanted:
            diff = np.abs(r.read(t).astype(np.int16) - expected[t].astype(np.int16))
            assert diff.mean() < 0.1 and np.percentile(diff, 99) <= 1, (t, diff.mean(), np.percentile(diff, 99))


@pytest.mark.parametrize("cam", ["cam01", "cam02"])        # H.264 with one keyframe; VP9 with keyframes 0 and 60
def test_demo_random_access_equals_sequential(cam):
    order = [99, 3, 50, 51, 0, 3, 61, 59]
    reference = {}
    with VideoReader(video(cam)) as seq:
        for t in range(100):
            img = seq.read(t)
            if t in order:
                reference[t] = img
    with VideoReader(video(cam)) as r:
        for t in order:
            assert np.array_equal(r.read(t), reference[t]), t
        assert np.array_equal(r.read(0), r.read(0))                  # the same frame twice (kept, not re-decoded)


def test_out_of_order_reads_near_the_last_one_do_not_seek():
    """The data set's two prefetch threads may ask for t+2 before t+1: no seek back to the keyframe for that."""
    with VideoReader(video("cam01")) as r:                       # one keyframe: a seek decodes from frame 0
        frames = {t: r.read(t) for t in (0, 1, 2, 3, 4, 5)}
        seeks = r.seeks
        for t in (12, 11, 10, 13, 11):           # 6…12 decoded in passing, the last 4 kept
            frames[t] = r.read(t)
        assert r.seeks == seeks
        r.read(3)                                                  # too far back: seeks
        assert r.seeks == seeks + 1
    with VideoReader(video("cam01")) as seq:
        for t in range(14):
            if t in frames:
                assert np.array_equal(seq.read(t), frames[t]), t


def test_single_threaded_decoder_is_bit_identical():
    with VideoReader(video("cam03"), threads=1) as one, VideoReader(video("cam03")) as auto:
        for t in (0, 1, 2, 9, 4):
            assert np.array_equal(one.read(t), auto.read(t)), t


# ---------------------------------------------------------------------- timing quirks (synthetic)
@pytest.mark.parametrize("kind", ["mkv", "avi", "mov"])
def test_frames_identified_by_timestamp(synth, kind):
    """Streams whose first pts is not 0, with B-frames: frame t is the t-th picture in display order, whether
    read in order or at random, and the frame count is exact even without one in the header (mkv)."""
    with av.open(str(synth[kind])) as c:
        header_frames, start = c.streams.video[0].frames, c.streams.video[0].start_time
    if kind == "mkv":
        assert header_frames == 0 and start > 0                     # what this test is about
    with VideoReader(synth[kind]) as r:
        assert (r.n_frames, r.fps, r.width, r.height) == (30, 30.0, 64, 48)
        sequential = [r.read(t) for t in range(30)]
        for t, img in enumerate(sequential):
            grey, red = img[36:, 40:].mean(), img[:20, :28].mean(axis=(0, 1))
            assert abs(grey - 8 * t) < 2, (t, grey)
            assert red[0] > 240 and red[1:].max() < 15, (t, red)
        for t in (29, 3, 17, 16, 0, 12, 13, 14, 28, 5):
            assert np.array_equal(r.read(t), sequential[t]), t


def test_rotated_video_is_read_upright_like_opencv(tmp_path):
    for degrees in (90, 180, -90):
        path = write_video(tmp_path / f"rot{degrees}.mp4", n=3, rotation=degrees)
        cap = cv2.VideoCapture(str(path))                          # OpenCV applies the display rotation
        with VideoReader(path) as r:
            assert r.rotation == degrees
            assert (r.width, r.height) == ((48, 64) if degrees in (90, -90) else (64, 48))
            for t in range(3):
                ok, bgr = cap.read()
                assert ok and np.array_equal(r.read(t), bgr[..., ::-1]), (degrees, t)
        cap.release()


def test_reader_shared_between_threads(synth):
    with VideoReader(synth["mkv"]) as r:
        reference = [r.read(t) for t in range(30)]
        errors = []

        def forwards():
            for _ in range(3):
                for t in range(30):
                    if not np.array_equal(r.read(t), reference[t]):
                        errors.append(t)

        worker = threading.Thread(target=forwards)
        worker.start()
        for t in [29, 0, 15, 7, 22, 3] * 5:
            if not np.array_equal(r.read(t), reference[t]):
                errors.append(t)
        worker.join()
        assert errors == []


def test_read_index_and_close(synth):
    r = VideoReader(synth["avi"])
    for t in (-1, 30):
        with pytest.raises(IndexError):
            r.read(t)
    assert np.array_equal(r.read(np.int64(2)), r.read(2))
    r.close()
    r.close()
    with pytest.raises(ValueError):
        r.read(0)


# ---------------------------------------------------------------------- bad videos
def test_video_errors(tmp_path):
    text = tmp_path / "notes.mp4"
    text.write_text("this is not a video\n" * 20)
    expect_error(text, None, "not a readable video")

    raw = video("cam01").read_bytes()                              # index (moov) at the end: cut, it is gone
    (tmp_path / "cut01.mp4").write_bytes(raw[: len(raw) * 6 // 10])
    expect_error(tmp_path / "cut01.mp4", None, "not a readable video", "truncated")

    raw = video("cam02").read_bytes()                              # index at the front: frames are missing
    (tmp_path / "cut02.mp4").write_bytes(raw[: len(raw) // 2])
    expect_error(tmp_path / "cut02.mp4", "frames", "lists 100 frames", "truncated")
    (tmp_path / "header02.mp4").write_bytes(raw[:1900])               # the header only, no frame data
    expect_error(tmp_path / "header02.mp4", "frames", "no frames", "truncated")

    expect_error(tmp_path / "missing.mp4", None, "no such video file", call=open_frames)
    expect_error(tmp_path / "missing.mp4", None, "not found", call=VideoReader)

    audio = tmp_path / "audio.mp4"
    with av.open(str(audio), "w") as out:
        s = out.add_stream("aac", rate=44100)
        for i in range(4):
            frame = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
            frame.sample_rate, frame.pts = 44100, 1024 * i
            for p in s.encode(frame):
                out.mux(p)
        for p in s.encode():
            out.mux(p)
    expect_error(audio, "video stream", "no video stream", "audio")

    empty = tmp_path / "empty.avi"
    with av.open(str(empty), "w") as out:
        s = out.add_stream("mpeg4", rate=30)
        s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
        out.start_encoding()
    expect_error(empty, "frames", "no frames")

    expect_error(video("cam01"), "fps", "60 fps", "30 fps", fps=30)
    expect_error(video("cam01"), "fps", "positive", fps=0)
    with open_frames(video("cam01"), fps=60.01) as r:             # within the 1e-3 tolerance
        assert r.fps == 60.0


def test_failed_opens_leave_nothing_open(tmp_path):
    if not os.path.isdir("/proc/self/fd"):
        pytest.skip("needs /proc/self/fd")
    raw = video("cam02").read_bytes()
    (tmp_path / "cut.mp4").write_bytes(raw[: len(raw) // 2])
    (tmp_path / "text.mp4").write_text("not a video")
    before = len(os.listdir("/proc/self/fd"))
    for _ in range(5):
        for name in ("cut.mp4", "text.mp4"):
            with pytest.raises(InputError):
                VideoReader(tmp_path / name)
    assert len(os.listdir("/proc/self/fd")) == before


# ---------------------------------------------------------------------- image folders
def test_png_folder_reads_back(tmp_path):
    folder = tmp_path / "images" / "cam01"
    folder.mkdir(parents=True)
    for t in range(5):
        Image.fromarray(pattern(t)).save(folder / f"{t:06d}.png")
    Image.fromarray(pattern(5)[..., 0]).save(folder / "000005.png")            # grey
    Image.fromarray(np.dstack([pattern(6), np.full((48, 64), 255, np.uint8)])).save(folder / "000006.png")
    (folder / "notes.txt").write_text("ignored")
    (folder / ".000007.png").write_bytes(b"ignored: hidden")
    with open_frames(folder, fps=25) as r:
        assert isinstance(r, ImageFolderReader)
        assert (r.n_frames, r.fps, r.width, r.height) == (7, 25.0, 64, 48)
        for t in (3, 0, 4):
            assert np.array_equal(r.read(t), pattern(t)), t
        assert np.array_equal(r.read(5), np.repeat(pattern(5)[..., :1], 3, axis=2))
        assert np.array_equal(r.read(6), pattern(6))
        with pytest.raises(IndexError):
            r.read(7)


def test_jpg_folder_reads_back(tmp_path):
    for t in range(4):
        Image.fromarray(pattern(t)).save(tmp_path / f"frame_{t + 1:04d}.jpg", quality=95)
    with open_frames(tmp_path, fps=60) as r:
        assert [f.name for f in r.files] == [f"frame_{t:04d}.jpg" for t in (1, 2, 3, 4)]
        for t in range(4):
            img = r.read(t)
            assert np.array_equal(img, np.asarray(Image.open(r.files[t]).convert("RGB")))
            assert np.abs(img.astype(int) - pattern(t)).mean() < 2


def test_natural_order_and_formats(tmp_path):
    names = {1: "img1.png", 2: "img2.bmp", 3: "img3.tif", 9: "img9.png", 10: "img10.png", 11: "img11.jpeg"}
    for k in range(1, 12):
        name = names.get(k, f"img{k}.png")
        Image.fromarray(pattern(k)).save(tmp_path / name)
    r = ImageFolderReader(tmp_path, fps=30)
    assert [f.name for f in r.files][7:] == ["img8.png", "img9.png", "img10.png", "img11.jpeg"]
    for t in range(10):                                            # all lossless but the last
        assert np.array_equal(r.read(t), pattern(t + 1)), t


def test_image_folder_errors(tmp_path):
    def folder(name, files):
        d = tmp_path / name
        d.mkdir()
        for fname, size in files.items():
            Image.new("RGB", size).save(d / fname)
        return d

    expect_error(tmp_path / "nowhere", None, "no such", fps=30)
    expect_error(tmp_path / "nowhere", None, "not found", call=ImageFolderReader, fps=30)
    d = folder("empty", {})
    (d / "readme.txt").write_text("no frames here")
    expect_error(d, None, "no frames", fps=30)
    expect_error(folder("nofps", {"0.png": (4, 4)}), "fps", "give fps")
    expect_error(tmp_path / "nofps", "fps", "positive", fps=float("nan"))

    d = folder("gap", {"000000.png": (8, 6), "000001.png": (8, 6), "000003.png": (8, 6)})
    expect_error(d / "000003.png", "frame number", "000001.png to 000003.png", "frame 2 is missing",
                 call=lambda _, **kw: open_frames(d, **kw), fps=30)
    d = folder("size", {"000000.png": (8, 6), "000001.png": (8, 6), "000002.png": (6, 8)})
    expect_error(d / "000002.png", "size", "6×8", "000000.png is 8×6",
                 call=lambda _, **kw: open_frames(d, **kw), fps=30)
    d = folder("twice", {"frame_0001.png": (8, 6), "frame_1.jpg": (8, 6)})
    expect_error(d / "frame_1.jpg", "frame number", "frame_0001.png",
                 call=lambda _, **kw: open_frames(d, **kw), fps=30)
    d = folder("nonumber", {"000000.png": (8, 6), "cover.png": (8, 6)})
    expect_error(d / "cover.png", "frame number", "no frame number",
                 call=lambda _, **kw: open_frames(d, **kw), fps=30)

    d = folder("deep", {"000000.png": (8, 6)})
    Image.fromarray(np.zeros((6, 8), np.uint16)).save(d / "000001.png")       # 16-bit grey
    expect_error(d / "000001.png", "bit depth", "8-bit", call=lambda _, **kw: open_frames(d, **kw), fps=30)
    d = folder("broken", {"000000.png": (8, 6)})
    (d / "000001.png").write_text("not an image")
    expect_error(d / "000001.png", None, "unreadable image", call=lambda _, **kw: open_frames(d, **kw), fps=30)


# ---------------------------------------------------------------------- synchronisation
def test_demo_cameras_are_synchronised():
    readers = [VideoReader(video(c)) for c in CAMS]
    try:
        assert check_synchronised(readers, CAMS) == (100, 60.0)
    finally:
        for r in readers:
            r.close()


def test_synchronisation_errors(cut, tmp_path):
    cam01, cam03 = VideoReader(video("cam01")), VideoReader(video("cam03"))
    half, slow = VideoReader(cut["half"]), VideoReader(cut["slow"])
    try:
        assert (half.n_frames, half.fps, slow.n_frames, slow.fps) == (50, 60.0, 100, 30.0)
        expect_error(cut["half"], "frame count", "half.mp4 has 50 frames, cam01.mp4 has 100",
                     call=lambda _: check_synchronised([cam01, cam03, half]))
        expect_error(cut["half"], "frame count", "half.mp4 has 50 frames",       # the majority is right
                     call=lambda _: check_synchronised([half, cam01, cam03]))
        expect_error(cut["half"], "frame count", "cam02 (half.mp4) has 50 frames, cam01.mp4 has 100",
                     call=lambda _: check_synchronised([cam01, half], ["cam01", "cam02"]))
        expect_error(cut["slow"], "fps", "slow.mp4 runs at 30 fps, cam01.mp4 at 60 fps",
                     call=lambda _: check_synchronised([cam01, slow, cam03]))
        with pytest.raises(ValueError):
            check_synchronised([cam01, cam03], ["cam01"])
    finally:
        for r in (cam01, cam03, half, slow):
            r.close()

    # an image folder next to a video: 30 frames at 30 fps (within 1e-3 of it, or not)
    clip = write_video(tmp_path / "clip.mkv")
    for t in range(30):
        Image.fromarray(pattern(t)).save(tmp_path / f"{t:06d}.png")
    with VideoReader(clip) as v:
        assert check_synchronised([v, ImageFolderReader(tmp_path, fps=29.99)]) == (30, 30.0)
        expect_error(tmp_path, "fps", "29.9 fps", call=lambda _: check_synchronised([v, ImageFolderReader(
            tmp_path, fps=29.9)]))
