"""Segment writer, spool recovery after a kill, and the disk budget."""

import json

import numpy as np
import pytest

from skyfix.node.disk import enforce_budget
from skyfix.node.segment import SegmentWriter, Spool, sha256_file
from skyfix.node.sources import SyntheticSource, fit_to_size
from skyfix.survey import read_frames_csv, video_frame_count


def record(spool: Spool, n_frames=12, t0=1.8e9, size=64, seed=0, drop=0.0):
    src = SyntheticSource(size, size, 30.0, realtime=False, seed=seed, start_unix_s=t0,
                          drop_probability=drop)
    f = src.read()
    w = SegmentWriter(spool.dir, "A", f.t_host_unix_s, size, size, 30.0)
    for _ in range(n_frames):
        w.add(f.image, f.t_host_unix_s)
        f = src.read()
    return w.close(), src


def test_segment_is_survey_v1_with_fit_and_hashes(tmp_path):
    spool = Spool(tmp_path)
    seg, src = record(spool, n_frames=90, drop=0.05, seed=4)
    meta = seg.meta()
    video = spool.dir / f"{seg.name}.mp4"
    t = read_frames_csv(spool.dir / f"{seg.name}.frames.csv")
    assert video_frame_count(video) == len(t) == meta["n_frames"] == 90
    true = np.array(src.true_t_unix_s[:90])
    assert np.abs(t - true).max() < 1e-3  # fitted stamps within 1 ms of truth
    assert meta["timing"]["dropped_frames"] == round((true[-1] - true[0]) * 30) - 89
    assert len(meta["frames"]["t_raw_unix_s"]) == 90
    for f in meta["files"]:
        assert sha256_file(spool.dir / f["name"]) == f["sha256"]
    assert meta["clock"]["at_start"]["source"]
    assert not list((spool.dir / "incoming").iterdir())
    assert [s.name for s in spool.pending()] == [seg.name]


def test_fit_to_size_centre_crops_then_scales():
    img = np.zeros((480, 640), np.uint8)
    img[:, 80:560] = 200  # the central square
    out = fit_to_size(img, 96, 96)
    assert out.shape == (96, 96) and out.min() == 200


def test_recover_moves_interrupted_and_inconsistent_segments(tmp_path):
    spool = Spool(tmp_path)
    good, _ = record(spool, t0=1.8e9)
    bad, _ = record(spool, t0=1.8e9 + 10)
    (spool.dir / f"{bad.name}.mp4").write_bytes(b"truncated")  # size no longer matches
    (spool.dir / "incoming" / "20270101T000000_000Z.mp4").write_bytes(b"\0" * 100)
    (spool.dir / "20270101T000500_000Z.mp4").write_bytes(b"\0" * 10)  # no JSON
    moved = spool.recover()
    assert sorted(moved) == sorted([bad.name, "20270101T000000_000Z", "20270101T000500_000Z"])
    assert [s.name for s in spool.segments()] == [good.name]
    for name in moved:
        reason = json.loads((spool.partial_dir / name / "REASON.json").read_text())
        assert reason["segment"] == name and reason["reason"]


def test_disk_budget_deletes_uploaded_oldest_first(tmp_path):
    spool = Spool(tmp_path)
    segs = [record(spool, t0=1.8e9 + 10 * i)[0] for i in range(4)]
    for s in segs[:2]:
        spool.mark_uploaded(s)
    (spool.partial_dir / "old").mkdir(parents=True)
    (spool.partial_dir / "old" / "x.mp4").write_bytes(b"\0" * 100)
    size = segs[0].size_bytes()
    budget = spool.usage_bytes() + size // 2  # the next segment needs one to go
    res = enforce_budget(spool, budget, 0, "stop", size, disk_free=lambda: 10**12)
    assert res.ok and res.deleted_uploaded == [segs[0].name] and not res.deleted_not_uploaded
    assert res.deleted_partial == ["old"]
    assert [s.name for s in spool.segments()] == [s.name for s in segs[1:]]


def test_disk_full_stop_policy_keeps_unuploaded(tmp_path, caplog):
    spool = Spool(tmp_path)
    for i in range(3):
        record(spool, t0=1.8e9 + 10 * i)
    res = enforce_budget(spool, spool.usage_bytes(), 0, "stop", 10_000,
                         disk_free=lambda: 10**12)
    assert not res.ok and "DISK FULL" in res.message
    assert len(spool.segments()) == 3
    assert any("DISK FULL" in r.message and r.levelname == "ERROR" for r in caplog.records)


def test_disk_full_overwrite_policy_deletes_oldest_unuploaded(tmp_path, caplog):
    spool = Spool(tmp_path)
    segs = [record(spool, t0=1.8e9 + 10 * i)[0] for i in range(3)]
    res = enforce_budget(spool, spool.usage_bytes() + 10, 0, "overwrite_oldest",
                         segs[0].size_bytes(), disk_free=lambda: 10**12)
    assert res.ok and res.deleted_not_uploaded == [segs[0].name]
    assert any("NEVER UPLOADED" in r.message for r in caplog.records)
    # min_free_bytes also counts
    res = enforce_budget(spool, 10**12, 10**6, "stop", 1000, disk_free=lambda: 10**5)
    assert not res.ok


def test_file_and_opencv_sources_replay_a_segment(tmp_path):
    from skyfix.node.sources import FileSource, OpenCVSource

    spool = Spool(tmp_path)
    seg, _ = record(spool, n_frames=30)
    video = spool.dir / f"{seg.name}.mp4"
    stamps = read_frames_csv(spool.dir / f"{seg.name}.frames.csv")
    src = FileSource(video)
    got = []
    while (f := src.read()) is not None:
        got.append(f)
    src.close()
    assert len(got) == 30 and got[0].image.shape == (64, 64)
    np.testing.assert_allclose([f.t_host_unix_s for f in got], stamps)
    cv = OpenCVSource(str(video), 64, 64, 30.0)
    n = 0
    while (f := cv.read()) is not None and n < 100:
        n += 1
        assert f.image.shape[:2] == (64, 64)
    cv.close()
    assert n == 30


@pytest.mark.parametrize("policy", ["stop", "overwrite_oldest"])
def test_agent_disk_full_policies(tmp_path, caplog, policy):
    from skyfix.node.agent import NodeAgent
    from skyfix.node.config import load_node_config

    estimate = int(10_000 / 8 * 1.0 * 1.5) + (1 << 16)  # the agent's reserve per segment
    cfg = tmp_path / "node.toml"
    cfg.write_text(f'site = "D"\ndata_dir = "data"\n[camera]\nsource = "synthetic"\n'
                   f'width_px = 64\nheight_px = 64\nrealtime = false\n'
                   f'[segment]\nduration_s = 1.0\nbitrate_bps = 10000\n'
                   f'[disk]\nbudget_bytes = {estimate + 12_000}\nmin_free_bytes = 0\n'
                   f'full_policy = "{policy}"\n')
    agent = NodeAgent(load_node_config(cfg))
    # "stop" pauses recording until the time limit; "overwrite_oldest" keeps recording, so
    # it is bounded by a segment count (a 2.5 s limit recorded only one on a loaded machine)
    stats = (agent.run(max_runtime_s=2.5) if policy == "stop"
             else agent.run(max_segments=12, max_runtime_s=120))
    kept = agent.spool.segments()
    assert agent.spool.usage_bytes() <= estimate + 12_000
    if policy == "stop":
        assert 1 <= stats.segments_recorded == len(kept)  # nothing deleted, recording paused
        assert "DISK FULL" in agent.last_error and "STOPPED" in agent.last_error
        assert any("DISK FULL" in r.message and r.levelname == "ERROR" for r in caplog.records)
    else:
        assert stats.segments_recorded > len(kept) >= 1  # oldest overwritten, still recording
        assert kept[-1].meta()["t_end_unix_s"] > kept[0].meta()["t_start_unix_s"]
        assert any("NEVER UPLOADED" in r.message for r in caplog.records)


def test_sigterm_closes_the_segment_being_recorded(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    cfg = tmp_path / "node.toml"
    cfg.write_text('site = "T"\ndata_dir = "data"\n[camera]\nsource = "synthetic"\n'
                   'width_px = 64\nheight_px = 64\nrealtime = true\n'
                   '[segment]\nduration_s = 30.0\n')
    proc = subprocess.Popen([sys.executable, "-m", "skyfix", "node", "run", "--config",
                             str(cfg), "--max-runtime-s", "60"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    spool = Spool(tmp_path / "data")
    try:
        deadline = time.monotonic() + 30
        while not list((spool.dir / "incoming").glob("*.mp4")) and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    segs = spool.segments()
    assert len(segs) == 1 and not list((spool.dir / "incoming").iterdir())
    n = segs[0].meta()["n_frames"]
    assert 1 <= n < 30 * 30  # shorter than a full segment, but whole:
    assert video_frame_count(spool.dir / f"{segs[0].name}.mp4") == n
