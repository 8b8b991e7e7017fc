"""detect_video on encoded synthetic videos: centroids, crops, angles, bad input."""

import math

import cv2
import numpy as np
import pytest

from skyfix.camera import load_camera_toml
from skyfix.detect import DetectConfig, detect_video
from skyfix.detect.synthetic import SynthObject, make_synthetic_video, write_camera_toml
from skyfix.detect.video_detect import DetectionError, build_mask
from skyfix.survey import VideoSegment, frames_csv_for

N = 40
OBJS = [SynthObject(60.3, 100.7, 2.37, 0.61, 4.0, 3.0, -50.0),
        SynthObject(200.1, 250.2, -0.9, -1.3, 2.5, 2.5, 40.0)]


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    d = tmp_path_factory.mktemp("vid")
    truth = make_synthetic_video(d / "seg.mp4", N, OBJS)
    cam = load_camera_toml(write_camera_toml(d / "camera.toml", center_px=(159.5, 159.5),
                                             px_per_deg=150.4 / 95.0, heading_deg=30.0))
    return d, VideoSegment(d / "seg.mp4", frames_csv_for(d / "seg.mp4")), cam, truth


def match(df, truth, max_px=3.0):
    m = df.merge(truth, on="frame_index", suffixes=("", "_t"))
    m["err"] = np.hypot(m["u_px"] - m["u_px_t"], m["v_px"] - m["v_px_t"])
    return m[m["err"] <= max_px]


def test_detect_video_recall_and_subpixel_centroid_after_h264(video):
    d, seg, cam, truth = video
    df = detect_video(seg, cam, "A", DetectConfig())
    assert df.attrs["skyfix"]["complete"]
    m = match(df, truth)
    for k in (0, 1):
        mk = m[m["object_id"] == k]
        assert mk["frame_index"].nunique() >= N - 1  # all but frame 0 (no reference yet)
        assert math.sqrt((mk["err"] ** 2).mean()) < 0.25
    assert len(df) == len(m)  # nothing else detected
    # det_id = ordinal * 10^7 + running number, times from frames.csv
    assert list(df["det_id"]) == list(range(len(df)))
    t = seg.timestamps()
    assert np.allclose(df["t_unix_s"], t[df["frame_index"]])


def test_angles_rays_and_crops(video):
    d, seg, cam, truth = video
    df = detect_video(seg, cam, "A", video_ordinal=3)
    assert (df["det_id"] // 10**7 == 3).all()
    az, el = cam.pixel_to_az_el_deg(df["u_px"].to_numpy(), df["v_px"].to_numpy())
    assert np.allclose(df["azimuth_deg"], az) and np.allclose(df["elevation_deg"], el)
    rays = df[["ray_e", "ray_n", "ray_u"]].to_numpy()
    assert np.allclose(np.linalg.norm(rays, axis=1), 1.0)
    back_u, back_v = cam.enu_to_pixel(rays)
    assert np.allclose(back_u, df["u_px"], atol=1e-6) and np.allclose(back_v, df["v_px"], atol=1e-6)
    for _, r in df.iterrows():
        img = cv2.imdecode(np.frombuffer(r["crop_png"], np.uint8), cv2.IMREAD_UNCHANGED)
        assert img.ndim == 3 and img.shape[2] == 3
        assert min(img.shape[:2]) >= 16 or r["bbox_x_px"] < 8 or r["bbox_y_px"] < 8
        assert img.shape[1] >= 1.9 * r["bbox_w_px"] and img.shape[0] >= 1.9 * r["bbox_h_px"]
        # the object (dark or bright) is in the middle of the crop
        g = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(float)
        h, w = g.shape
        centre = g[h // 2 - 1:h // 2 + 2, w // 2 - 1:w // 2 + 2].mean()
        assert abs(centre - np.median(g)) > 10


def test_colour_crop_keeps_hue(tmp_path):
    # a red object on a blue sky, written in colour: the crop must be red in the middle
    from skyfix.video import VideoWriter
    from skyfix.survey import write_frames_csv

    path = tmp_path / "c.mp4"
    with VideoWriter(path, 160, 160, bitrate_bps=4_000_000) as w:
        for i in range(10):
            img = np.zeros((160, 160, 3), np.uint8)
            cv2.circle(img, (80, 80), 75, (200, 150, 100), -1)
            cv2.circle(img, (40 + 4 * i, 80), 5, (30, 30, 220), -1)
            w.write(img)
    write_frames_csv(frames_csv_for(path), 1e9 + np.arange(10) / 30)
    cam = load_camera_toml(write_camera_toml(tmp_path / "cam.toml", width_px=160, height_px=160,
                                             center_px=(79.5, 79.5), px_per_deg=75 / 95))
    df = detect_video(VideoSegment(path, frames_csv_for(path)), cam, "A")
    assert len(df) >= 8
    img = cv2.imdecode(np.frombuffer(df["crop_png"].iloc[3], np.uint8), cv2.IMREAD_COLOR)
    b, g, r = img[img.shape[0] // 2, img.shape[1] // 2].astype(int)
    assert r > b + 80 and r > g + 80


def test_elevation_mask_and_polygon(video):
    d, seg, cam, truth = video
    # both objects climb from ~20 to ~65 deg elevation during the video
    df = detect_video(seg, cam, "A", DetectConfig(elevation_min_deg=40.0))
    assert (df["elevation_deg"] >= 39.0).all()
    m = match(df, truth).set_index(["frame_index", "object_id"])
    _, el_t = cam.pixel_to_az_el_deg(truth["u_px"].to_numpy(), truth["v_px"].to_numpy())
    for (i, k), el in zip(zip(truth["frame_index"], truth["object_id"]), el_t):
        if el < 37.0:
            assert (i, k) not in m.index
        elif el > 43.0 and i > 0:
            assert (i, k) in m.index
    poly = [[140, 180], [260, 180], [260, 300], [140, 300]]
    df = detect_video(seg, cam, "A", DetectConfig(masks={"A": [poly]}))
    assert set(match(df, truth)["object_id"]) == {0}
    df = detect_video(seg, cam, "B", DetectConfig(masks={"A": [poly]}))  # other site's mask
    assert set(match(df, truth)["object_id"]) == {0, 1}
    mask = build_mask(cam, DetectConfig(elevation_min_deg=0.0), "A")
    assert mask[160, 160] == 255 and mask[0, 0] == 0


def test_frames_csv_longer_or_shorter_than_video(tmp_path):
    cam_path = write_camera_toml(tmp_path / "cam.toml", center_px=(159.5, 159.5),
                                 px_per_deg=150.4 / 95.0)
    cam = load_camera_toml(cam_path)
    for rows, what in ((N + 5, "ends after 40 frames"), (N - 5, "has more frames")):
        p = tmp_path / f"v{rows}.mp4"
        make_synthetic_video(p, N, OBJS[:1], frames_csv_rows=rows)
        seg = VideoSegment(p, frames_csv_for(p))
        with pytest.raises(DetectionError, match=what) as ei:
            detect_video(seg, cam, "A")
        assert p.name in str(ei.value)
        df = detect_video(seg, cam, "A", on_error="keep")
        assert not df.attrs["skyfix"]["complete"] and len(df) >= min(rows, N) - 2


def test_truncated_and_corrupt_videos(tmp_path):
    cam = load_camera_toml(write_camera_toml(tmp_path / "cam.toml", center_px=(159.5, 159.5),
                                             px_per_deg=150.4 / 95.0))
    # truncated Matroska: decodes up to the cut, then the frame count is short
    p = tmp_path / "t.mkv"
    make_synthetic_video(p, 60, OBJS[:1])
    data = p.read_bytes()
    p.write_bytes(data[:len(data) // 2])
    seg = VideoSegment(p, frames_csv_for(p))
    with pytest.raises(DetectionError, match=r"t\.mkv.*frame \d+"):
        detect_video(seg, cam, "A")
    df = detect_video(seg, cam, "A", on_error="keep")
    st = df.attrs["skyfix"]
    assert not st["complete"] and 10 < st["frames_decoded"] < 60
    assert len(df) >= st["frames_decoded"] - 2
    # truncated MP4 (index at the end): cannot be opened, error names the file
    p = tmp_path / "t.mp4"
    make_synthetic_video(p, 30, OBJS[:1])
    p.write_bytes(p.read_bytes()[:5000])
    with pytest.raises(DetectionError, match=r"t\.mp4: cannot open video"):
        detect_video(VideoSegment(p, frames_csv_for(p)), cam, "A")
    # packets that fail to decode mid-file are counted and reported with their frame, and
    # the frames after them keep their own timestamps (frame_index stays aligned)
    import av

    p = tmp_path / "c.mp4"
    truth = make_synthetic_video(p, 60, OBJS[:1])
    with av.open(str(p)) as c:
        packets = [(q.pos, q.size) for q in c.demux(c.streams.video[0]) if q.size]
    b = bytearray(p.read_bytes())
    for i in (20, 30, 40):
        pos, size = packets[i]
        b[pos:pos + size] = b"\xff" * size
    p.write_bytes(bytes(b))
    df = detect_video(VideoSegment(p, frames_csv_for(p)), cam, "A")
    st = df.attrs["skyfix"]
    assert [i for i, _ in st["decode_errors"]] == [20, 30, 40]
    assert st["frames_decoded"] == 57 and st["complete"]
    assert not set(df["frame_index"]) & {20, 30, 40}
    m = match(df, truth, max_px=1.0)
    later = m[m["frame_index"] > 42]
    # (frames after a lost packet are damaged until the next key frame; any that match to
    # 1 px prove the alignment: shifted by 3 frames they would be 7 px off)
    assert later["frame_index"].nunique() >= 5


def test_frame_size_must_match_camera(video, tmp_path):
    d, seg, cam, truth = video
    other = load_camera_toml(write_camera_toml(tmp_path / "c.toml", width_px=640, height_px=480,
                                               center_px=(320, 240)))
    with pytest.raises(DetectionError, match="320x320 px but camera.toml says 640x480"):
        detect_video(seg, other, "A")


@pytest.mark.parametrize("level", [0, 1, 3])
def test_crop_png_is_lossless_at_every_level(level):
    """The crops' PNG settings (level, "sub" filter, run-length strategy) keep every pixel."""
    from skyfix.detect.video_detect import _crop_png

    rng = np.random.default_rng(level)
    img = cv2.GaussianBlur(rng.integers(0, 256, (200, 300, 3), dtype=np.uint8), (0, 0), 1.5)
    img[80:120, 100:160] = (30, 40, 200)

    class Frame:  # the part of DecodedFrame that _crop_png uses
        def crop_bgr(self, x, y, w, h):
            return img[max(0, y):y + h, max(0, x):x + w]

    cfg = DetectConfig(png_compression=level)
    for box in [(100, 80, 60, 40), (5, 3, 10, 8), (0, 0, 150, 150)]:
        data = _crop_png(Frame(), *box, cfg)
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        got = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        x, y, w, h = box
        cw = max(cfg.crop_min_px, math.ceil(w * (1 + 2 * cfg.crop_margin)))
        ch = max(cfg.crop_min_px, math.ceil(h * (1 + 2 * cfg.crop_margin)))
        x0, y0 = round(x + w / 2 - cw / 2), round(y + h / 2 - ch / 2)
        want = Frame().crop_bgr(x0, y0, cw, ch)
        if max(want.shape[:2]) <= cfg.crop_max_px:
            assert np.array_equal(got, want)
        else:  # scaled down to crop_max_px, still decoded exactly as encoded
            assert max(got.shape[:2]) == cfg.crop_max_px
