"""End to end on 127.0.0.1: real server and node processes; crashes, cuts and restarts.

After each scenario: every complete segment of every node is on the server exactly once with
the right SHA-256, nothing partial is catalogued, and nothing is left half-uploaded."""

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from skyfix.errors import ConfigError, DataError
from skyfix.node.agent import NodeAgent
from skyfix.node.config import load_node_config
from skyfix.node.segment import SegmentWriter, Spool
from skyfix.node.sources import SyntheticSource
from skyfix.server.export import export_survey
from skyfix.server.testing import ServerProcess, free_port, segment_files_ok
from skyfix.survey import load_survey

pytestmark = pytest.mark.slow
API = "/api/v1"
CAMERA = ('model = "equidistant"\npx_per_deg = 0.4\ncenter_px = [48.0, 48.0]\n'
          'width_px = 96\nheight_px = 96\nheading_deg = 0.0\n')


def node_toml(root: Path, site: str, url: str, token: str, *, realtime=False, size=96,
              duration_s=1.0, chunk=4096, lat=52.0, noise=0.0) -> Path:
    d = root / site
    d.mkdir(parents=True, exist_ok=True)
    (d / "camera.toml").write_text(CAMERA)
    p = d / "node.toml"
    p.write_text(f'site = "{site}"\ndata_dir = "data"\n'
                 f'[camera]\nsource = "synthetic"\nwidth_px = {size}\nheight_px = {size}\n'
                 f'realtime = {str(realtime).lower()}\nseed = {sum(map(ord, site))}\n'
                 f'noise_sigma = {noise}\n'
                 f'[segment]\nduration_s = {duration_s}\n'
                 f'[upload]\nurl = "{url}"\ntoken = "{token}"\nchunk_bytes = {chunk}\n'
                 'timeout_s = 5\nbackoff_initial_s = 0.05\nbackoff_max_s = 0.5\n'
                 '[heartbeat]\ninterval_s = 0.5\n'
                 f'[location]\nlat_deg = {lat}\nlon_deg = 4.0\nalt_m = 3.0\n'
                 'camera_toml = "camera.toml"\n')
    return p


def start_node(cfg: Path, *args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "skyfix", "node", "run", "--config",
                             str(cfg), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def catalogue(srv: ServerProcess, token: str, site: str) -> list[dict]:
    r = httpx.get(f"{srv.url}{API}/sites/{site}/segments", headers=srv.auth(token), timeout=10)
    assert r.status_code == 200
    return r.json()["segments"]


def check_site(srv: ServerProcess, token: str, site: str, spool: Spool) -> int:
    """Every local complete segment on the server once, checksums right, no partial there."""
    rows = catalogue(srv, token, site)
    names = [r["name"] for r in rows]
    assert len(names) == len(set(names))
    local = {s.name: s for s in spool.segments()}
    assert set(names) == set(local), (sorted(names), sorted(local))
    for r in rows:
        meta = local[r["name"]].meta()
        by_name = {f["name"]: f["sha256"] for f in r["files"]}
        for f in meta["files"]:
            assert by_name[f["name"]] == f["sha256"]
        assert segment_files_ok(srv.data_dir, site, r["files"])
        assert r["n_frames"] == meta["n_frames"]
    partial = {p.name for p in spool.partial_dir.iterdir()} if spool.partial_dir.exists() else set()
    assert not partial & set(names)
    assert not list((srv.data_dir / "incoming" / site).glob("*/manifest.json"))
    return len(rows)


def wait(procs, timeout_s):
    outs = []
    for p in procs:
        try:
            out, _ = p.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            out, _ = p.communicate()
            pytest.fail(f"node did not finish in {timeout_s} s:\n{out[-3000:]}")
        outs.append(out)
        assert p.returncode == 0, out[-3000:]
    return outs


def test_three_nodes_server_killed_mid_upload_then_export(tmp_path):
    srv = ServerProcess(tmp_path / "server")
    srv.start()
    admin = srv.add_token("ops", admin=True)
    sites = ["north", "east", "south"]
    cfgs = [node_toml(tmp_path / "nodes", s, srv.url, srv.add_token(s), lat=52.0 + 0.01 * i,
                      noise=2.0)  # noisy frames: ~160 kB segments, uploads take a while
            for i, s in enumerate(sites)]
    procs = [start_node(c, "--max-segments", "4", "--exit-when-uploaded",
                        "--max-runtime-s", "100") for c in cfgs]
    killed_mid_upload = False
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            n = sum(len(catalogue(srv, admin, s)) for s in sites)
            busy = list((srv.data_dir / "incoming").glob("*/*/manifest.json"))
            if n >= 1 and busy:
                killed_mid_upload = True
                break
            if n >= 12:
                break
            time.sleep(0.02)
        srv.kill()
        time.sleep(1.5)  # nodes see connection refused, back off, retry
        srv.start()
        outs = wait(procs, 100)
        assert killed_mid_upload
        for out in outs:
            assert "recorded 4 segment(s)" in out and "pending 0" in out
        for s, c in zip(sites, cfgs):
            assert check_site(srv, admin, s, Spool(c.parent / "data")) == 4
        listing = httpx.get(f"{srv.url}{API}/sites", headers=srv.auth(admin)).json()["sites"]
        by = {d["site"]: d for d in listing}
        for s in sites:
            assert by[s]["segments"] == 4 and by[s]["calibrated"]
            assert by[s]["health"]["queue_length"] == 0
        rows = [r for s in sites for r in catalogue(srv, admin, s)]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        srv.stop()
    t1 = min(r["t_start_unix_s"] for r in rows) - 1
    t2 = max(r["t_end_unix_s"] for r in rows) + 1
    out = tmp_path / "survey"
    r = subprocess.run([sys.executable, "-m", "skyfix", "server", "export", "--data",
                        str(srv.data_dir), "--from", str(t1), "--to", str(t2), "-o", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    survey = load_survey(out / "survey.toml", check_videos=True)
    assert sorted(s.name for s in survey.sites) == sorted(sites)
    for site in survey.sites:
        assert len(site.videos) == 4 and site.camera is not None
        assert site.lat_deg == pytest.approx(52.0 + 0.01 * sites.index(site.name))
    # a second export into the same folder, or of an empty interval, is refused clearly
    with pytest.raises(ConfigError, match="empty folder"):
        export_survey(srv.data_dir, t1, t2, out)
    with pytest.raises(DataError, match="no complete segments"):
        export_survey(srv.data_dir, t2 + 10, t2 + 20, tmp_path / "empty")


def prefill(spool_root: Path, n: int, t0=1.9e9) -> Spool:
    spool = Spool(spool_root)
    for i in range(n):
        src = SyntheticSource(64, 64, 30.0, realtime=False, seed=i, start_unix_s=t0 + 5 * i)
        f = src.read()
        w = SegmentWriter(spool.dir, "cut", f.t_host_unix_s, 64, 64, 30.0)
        for _ in range(15):
            w.add(f.image, f.t_host_unix_s)
            f = src.read()
        w.close()
    return spool


class CutTransport(httpx.BaseTransport):
    """After ``after_ok`` answered requests, refuses the next ``count`` (a network cut)."""

    def __init__(self, after_ok: int, count: int):
        self.inner = httpx.HTTPTransport()
        self.ok, self.after_ok, self.count, self.refused = 0, after_ok, count, 0

    def handle_request(self, request):
        if self.ok >= self.after_ok and self.refused < self.count:
            self.refused += 1
            raise httpx.ConnectError("connection refused (simulated cut)", request=request)
        response = self.inner.handle_request(request)
        self.ok += 1
        return response


def test_network_cut_server_down_then_catch_up_in_order(tmp_path):
    port = free_port()
    srv = ServerProcess(tmp_path / "server", port=port)
    srv.data_dir.mkdir(parents=True)
    token = srv.add_token("cut")
    cfg_path = tmp_path / "node" / "node.toml"
    cfg_path.parent.mkdir()
    cfg_path.write_text(f'site = "cut"\ndata_dir = "data"\n[camera]\nsource = "synthetic"\n'
                        f'[upload]\nurl = "{srv.url}"\ntoken = "{token}"\nchunk_bytes = 1024\n'
                        'timeout_s = 5\nbackoff_initial_s = 0.05\nbackoff_max_s = 0.3\n'
                        '[heartbeat]\ninterval_s = 0.5\n')
    spool = prefill(cfg_path.parent / "data", 6)
    cut = CutTransport(8, 30)  # once the server is up, the network drops mid-upload
    agent = NodeAgent(load_node_config(cfg_path), transport=cut)
    agent.capture_done.set()
    th = threading.Thread(target=agent.upload_loop,
                          kwargs={"exit_when_drained": True, "max_runtime_s": 90})
    th.start()
    try:
        deadline = time.monotonic() + 20
        while agent.stats.upload_errors < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert agent.stats.upload_errors >= 3  # nothing listening: refused, retried
        srv.start()
        th.join(90)
        assert not th.is_alive()
        assert cut.refused == 30
        assert check_site(srv, token, "cut", spool) == 6
        rows = catalogue(srv, token, "cut")
        by_arrival = [r["name"] for r in sorted(rows, key=lambda r: r["received_unix_s"])]
        assert by_arrival == sorted(by_arrival)  # caught up in order
        assert agent.stats.segments_uploaded == 6 and not agent.stats.set_aside
    finally:
        agent.stop_event.set()
        th.join(10)
        srv.stop()


def test_node_killed_mid_segment_partial_never_uploaded(tmp_path):
    srv = ServerProcess(tmp_path / "server")
    srv.start()
    token = srv.add_token("kill")
    cfg = node_toml(tmp_path / "nodes", "kill", srv.url, token, realtime=True, size=64,
                    duration_s=1.0)
    spool = Spool(cfg.parent / "data")
    proc = start_node(cfg, "--max-runtime-s", "60")
    try:
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline:
            if any(s.uploaded for s in spool.segments()) and \
                    list((spool.dir / "incoming").glob("*.mp4")):
                break
            time.sleep(0.05)
        else:
            pytest.fail("node never uploaded a segment")
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        interrupted = [p.name.split(".")[0] for p in (spool.dir / "incoming").glob("*.mp4")]
        assert interrupted
        proc = start_node(cfg, "--max-segments", "1", "--exit-when-uploaded",
                          "--max-runtime-s", "60")
        out = wait([proc], 60)[0]
        assert "partial at start 1" in out and "pending 0" in out
        assert (spool.partial_dir / interrupted[0] / "REASON.json").is_file()
        n = check_site(srv, token, "kill", spool)
        assert n >= 2
        assert interrupted[0] not in {r["name"] for r in catalogue(srv, token, "kill")}
    finally:
        if proc.poll() is None:
            proc.kill()
        srv.stop()
