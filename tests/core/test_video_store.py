"""The video frame store (core.video_store): bit-exact through our reader and OpenCV, any cut point,
append after a cut, another program's video, and a full real filesystem."""

from __future__ import annotations

import errno
import os
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from cagecap.core.errors import SessionError
from cagecap.core.recovery import reconcile_camera, stored_frames
from cagecap.core.session import CameraRecorder, SessionReader, SessionWriter
from cagecap.core.video_store import VIDEO_NAME, VideoFrames, VideoStore, scan_video

from tests.conftest import mounted_tmpfs

LAYOUTS = {"mono8": ((), np.uint8), "mono16": ((), np.uint16), "bgr8": ((3,), np.uint8)}


def _seed() -> int:
    return int.from_bytes(os.urandom(4), "little")


def _frames(rng: np.random.Generator, kind: str, n: int) -> tuple[list[int], list[np.ndarray]]:
    """Increasing frame numbers with gaps, and random images of a random size of layout ``kind``."""
    extra, dtype = LAYOUTS[kind]
    h, w = int(rng.integers(8, 70)), int(rng.integers(8, 90))
    top = np.iinfo(dtype).max
    imgs = [rng.integers(0, top, (h, w, *extra), dtype=dtype, endpoint=True) for _ in range(n)]
    nums = np.cumsum(rng.integers(1, 4, n)) + int(rng.integers(0, 10**6))
    return nums.tolist(), imgs


def _write(path: Path, nums: list[int], imgs: list[np.ndarray]) -> None:
    with VideoStore(path) as vs:
        for f, img in zip(nums, imgs):
            vs.write(f, 10**18 + 1000 * f, img)


def _opencv_frames(path: Path, kind: str) -> list[np.ndarray]:
    """Every frame OpenCV decodes from ``path``, in file order (mono as HxW, as our reader gives it)."""
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG, [cv2.CAP_PROP_CONVERT_RGB, 0])
    out = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        out.append(img.reshape(img.shape[:2]) if kind != "bgr8" else img)
    cap.release()
    return out


@pytest.mark.parametrize("kind", sorted(LAYOUTS))
def test_round_trip_bit_exact_ours_and_opencv(tmp_path: Path, kind: str) -> None:
    for seed in (_seed(), _seed()):
        rng = np.random.default_rng(seed)
        nums, imgs = _frames(rng, kind, int(rng.integers(1, 12)))
        path = tmp_path / f"{seed}.mkv"
        _write(path, nums, imgs)
        index = scan_video(path)
        assert index is not None and index.frames.tolist() == nums and index.trailer  # the Cues of the close
        assert index.timestamps_ns.tolist() == [10**18 + 1000 * f for f in nums]
        with VideoFrames(path) as r:
            assert all(np.array_equal(r.image(f), img) for f, img in zip(nums, imgs)), seed
            with pytest.raises(SessionError, match="not in the video"):
                r.image(nums[-1] + 1)
        decoded = _opencv_frames(path, kind)
        assert len(decoded) == len(imgs) and all(np.array_equal(d, i) for d, i in zip(decoded, imgs)), seed
        cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG, [cv2.CAP_PROP_CONVERT_RGB, 0])
        assert cap.get(cv2.CAP_PROP_FRAME_COUNT) == len(imgs)  # Duration and Cues written at close: OpenCV seeks
        for k in rng.permutation(len(imgs))[:4].tolist():
            cap.set(cv2.CAP_PROP_POS_FRAMES, k)
            ok, img = cap.read()
            assert ok and np.array_equal(img.reshape(imgs[k].shape), imgs[k]), (seed, k)
        cap.release()


@pytest.mark.parametrize("kind", sorted(LAYOUTS))
def test_cut_anywhere_keeps_the_complete_frames_and_appends(tmp_path: Path, kind: str) -> None:
    """A file cut at any byte (a killed writer) holds exactly the frames before the cut; a resumed store
    cuts the torn rest and continues the same file, which OpenCV reads whole."""
    rng = np.random.default_rng(_seed())
    nums, imgs = _frames(rng, kind, 10)
    full = tmp_path / "full.mkv"
    _write(full, nums[:6], imgs[:6])
    index = scan_video(full)
    assert index is not None
    ends = [int(o) + imgs[0].nbytes for o in index.offsets.tolist()]  # where each frame's Cluster ends
    data = full.read_bytes()
    first = int(index.clusters[0])  # around the end of the header and the first Cluster's id and size
    cuts = sorted({int(c) for c in rng.integers(1, len(data), 25)} | {ends[2], ends[2] - 1, ends[2] + 1, 60}
                  | set(range(first - 70, first + 14, 3)) | {index.end, index.end + 5, len(data) - 1})
    for cut in cuts:
        path = tmp_path / f"cut{cut}.mkv"
        path.write_bytes(data[:cut])
        complete = sum(e <= cut for e in ends)
        got = scan_video(path)
        if got is None:  # cut inside the header: no frame was complete
            assert complete == 0 and cut < int(index.offsets[0]), cut
        else:
            assert got.frames.tolist() == nums[:complete], cut
        with VideoStore(path) as vs:
            assert vs.resumed_frames == complete
            for f, img in zip(nums[6:], imgs[6:]):
                vs.write(f, 5, img)
        again = scan_video(path)
        assert again is not None and again.frames.tolist() == nums[:complete] + nums[6:]
        decoded = _opencv_frames(path, kind)
        want = imgs[:complete] + imgs[6:]
        assert len(decoded) == len(want) and all(np.array_equal(d, w) for d, w in zip(decoded, want)), cut


def test_layout_change_and_foreign_video_are_refused(tmp_path: Path) -> None:
    path = tmp_path / VIDEO_NAME
    with VideoStore(path) as vs:
        vs.write(0, 0, np.zeros((10, 12), np.uint8))
        with pytest.raises(SessionError, match="the video holds"):
            vs.write(1, 0, np.zeros((10, 12, 3), np.uint8))
        with pytest.raises(SessionError, match="mono or 8-bit BGR"):
            vs.write(1, 0, np.zeros((10, 12), np.float32))
    foreign = tmp_path / "foreign.avi"
    w = cv2.VideoWriter(str(foreign), cv2.VideoWriter_fourcc(*"MJPG"), 10, (32, 24))
    w.write(np.full((24, 32, 3), 128, np.uint8))
    w.release()
    assert scan_video(foreign) is None
    with pytest.raises(SessionError, match="not a video this recorder wrote"):
        VideoStore(foreign)


def test_session_reads_another_programs_video_through_opencv(tmp_path: Path, rig8) -> None:  # noqa: ANN001
    """docs/formats.md: <cam>/video.* may be any lossless video OpenCV reads (here FFV1 in Matroska)."""
    out = tmp_path / "s"
    SessionWriter(out, rig8, ["cam0"], write_images=False).close()
    rng = np.random.default_rng(_seed())
    imgs = [rng.integers(0, 256, (24, 32, 3), dtype=np.uint8) for _ in range(5)]
    w = cv2.VideoWriter(str(out / "cam0" / VIDEO_NAME), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"FFV1"), 10, (32, 24))
    for img in imgs:
        w.write(img)
    w.release()
    with open(out / "cam0" / "frames.csv", "a") as f:
        f.write("".join(f"{n},{n}\n" for n in (3, 4, 6, 7, 9)))
    take = SessionReader(out).camera("cam0")
    assert take.has_images
    for n, img in zip((3, 4, 6, 7, 9), imgs):
        assert np.array_equal(take.image(n), img)
    take.close()


@pytest.fixture
def tiny_disk(tmp_path: Path) -> Iterator[Path]:
    with mounted_tmpfs(tmp_path / "tiny", "1m") as mnt:
        yield mnt


def test_full_disk_stops_with_a_reason_and_keeps_every_frame(tiny_disk: Path, rig8) -> None:  # noqa: ANN001
    """On a real 1 MB filesystem: the write that does not fit fails with ENOSPC, the video is cut back to
    its last complete frame, the recorder says "disk full ... at frame N", every earlier frame reads back."""
    rng = np.random.default_rng(_seed())
    out = tiny_disk / "s"
    SessionWriter(out, rig8, ["cam0"], store="video").close()
    truth = {}
    rec = CameraRecorder(out / "cam0", store="video")
    with pytest.raises(SessionError, match=r"disk full on .* at frame (\d+); recording stopped") as err:
        for f in range(10**4):
            truth[f] = rng.integers(0, 256, (120, 160), dtype=np.uint8)  # 19 kB: ~50 fit
            rec.write(f, f, truth[f])
    rec.close()
    failed = int(str(err.value).split("at frame ")[1].split(";")[0])
    assert failed > 10 and isinstance(err.value.__cause__, OSError) and err.value.__cause__.errno == errno.ENOSPC
    take = SessionReader(out).camera("cam0")
    assert take.frames.tolist() == list(range(failed)) and stored_frames(out / "cam0") == set(range(failed))
    for f in range(failed):
        assert np.array_equal(take.image(f), truth[f])
    index = scan_video(out / "cam0" / VIDEO_NAME)
    assert index is not None and (index.end == index.size or index.trailer)  # no torn frame left behind


_WRITER = """
import sys, numpy as np
from pathlib import Path
from cagecap.core.session import CameraRecorder
folder, seed, start = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
with CameraRecorder(folder, ("exposure_us",), store="video") as rec:
    for f in range(start, start + 100000):
        img = np.random.default_rng([seed, f]).integers(0, 256, (96, 128, 3), dtype=np.uint8)
        rec.write(f, 10**18 + f, img, None, (100.0,))
        if f == start + 20:
            print("going", flush=True)
"""


def _truth(seed: int, f: int) -> np.ndarray:
    return np.random.default_rng([seed, f]).integers(0, 256, (96, 128, 3), dtype=np.uint8)


def test_sigkilled_colour_recorder_keeps_every_row_and_appends(tmp_path: Path, rig8) -> None:  # noqa: ANN001
    """A real process recording BGR frames into video.mkv is SIGKILLed at a random moment (twice, the second
    time after it resumed the same folder): every frame in frames.csv reads back bit-exact, in order,
    through our reader and through OpenCV, and the resumed recording appended to the same file."""
    import signal
    import subprocess
    import sys
    import time

    seed = _seed()
    rng = np.random.default_rng(seed)
    out = tmp_path / "s"
    SessionWriter(out, rig8, ["cam0"], store="video", extra_columns=("exposure_us",)).close()
    folder = out / "cam0"
    starts = [0]
    for run in range(2):
        with subprocess.Popen([sys.executable, "-c", _WRITER, str(folder), str(seed), str(starts[-1])],
                              stdout=subprocess.PIPE, text=True) as proc:
            try:
                assert proc.stdout is not None and proc.stdout.readline().strip() == "going"
                time.sleep(float(rng.uniform(0.0, 0.3)))
                proc.send_signal(signal.SIGKILL)
                assert proc.wait(10) == -signal.SIGKILL
            finally:
                if proc.poll() is None:
                    proc.kill()
        take = SessionReader(out).camera("cam0")
        frames = take.frames.tolist()
        assert frames == sorted(frames) and len(frames) > 20 * (run + 1)
        for f in frames:
            assert np.array_equal(take.image(f), _truth(seed, f)), (run, f)
        starts.append(frames[-1] + 5)  # the next run starts a little later, as a restarted worker would
    decoded = _opencv_frames(folder / VIDEO_NAME, "bgr8")
    listed = SessionReader(out).camera("cam0").frames.tolist()
    assert len(decoded) >= len(listed)  # a frame without its row may follow (listed on the next resume)
    assert all(np.array_equal(d, _truth(seed, f)) for d, f in zip(decoded, listed))
    assert any(f >= starts[1] for f in listed)  # the second run's frames are in the same video
    # recovery (as the server's end of take runs it) lists a frame the kill left without a row and
    # writes the index a clean close would have: OpenCV counts the frames and seeks in the file
    assert not scan_video(folder / VIDEO_NAME).trailer
    rec = reconcile_camera(folder)
    listed = SessionReader(out).camera("cam0").frames.tolist()
    assert len(listed) == len(decoded) and rec.listed == listed[len(listed) - len(rec.listed):]
    index = scan_video(folder / VIDEO_NAME)
    assert index.trailer and index.frames.tolist() == listed
    assert "indexed" in (folder / "recovered.csv").read_text()
    cap = cv2.VideoCapture(str(folder / VIDEO_NAME), cv2.CAP_FFMPEG, [cv2.CAP_PROP_CONVERT_RGB, 0])
    try:
        assert cap.get(cv2.CAP_PROP_FRAME_COUNT) == len(listed)
        for k in rng.permutation(len(listed))[:4].tolist():
            cap.set(cv2.CAP_PROP_POS_FRAMES, k)
            ok, img = cap.read()
            assert ok and np.array_equal(img, _truth(seed, listed[k])), (seed, k)
    finally:
        cap.release()
    assert reconcile_camera(folder).listed == [] and scan_video(folder / VIDEO_NAME).trailer  # idempotent
    with VideoStore(folder / VIDEO_NAME) as vs:  # a later resume still appends (the index is cut, then rewritten)
        vs.write(listed[-1] + 1, 1, _truth(seed, listed[-1] + 1))
    assert scan_video(folder / VIDEO_NAME).frames.tolist() == [*listed, listed[-1] + 1]
