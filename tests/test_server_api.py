"""The upload API against a real uvicorn server process on 127.0.0.1: tokens, names,
limits, checksums, idempotency, resumption. Every refused request must be a clear 4xx."""

import hashlib
import json
import subprocess
import sys

import httpx
import pytest

from skyfix.node.segment import SegmentWriter, Spool
from skyfix.node.sources import SyntheticSource
from skyfix.node.uploader import CorruptLocalError, PermanentError, TransientError, Uploader
from skyfix.server.testing import ServerProcess, free_port, segment_files_ok

API = "/api/v1"


def make_segment(spool_root, t0, n_frames=20, size=64, seed=0):
    spool = Spool(spool_root)
    src = SyntheticSource(size, size, 30.0, realtime=False, seed=seed, start_unix_s=t0)
    f = src.read()
    w = SegmentWriter(spool.dir, "A", f.t_host_unix_s, size, size, 30.0)
    for _ in range(n_frames):
        w.add(f.image, f.t_host_unix_s)
        f = src.read()
    return w.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("srv")
    srv = ServerProcess(root / "data", args=["--max-chunk-mb", "0.0625", "--max-file-mb", "1"])
    srv.start()
    srv.tokens = {"A": srv.add_token("A", cli=True), "B": srv.add_token("B"),
                  "admin": srv.add_token("ops", admin=True)}
    srv.client = httpx.Client(base_url=srv.url, timeout=10)
    yield srv
    srv.client.close()
    srv.stop()
    log = srv.log_path.read_text()
    assert "Exception in ASGI application" not in log, log[-3000:]  # no 500s


def req(server, method, path, token=None, **kw):
    headers = kw.pop("headers", {})
    if token is not None:
        headers["Authorization"] = f"Bearer {token}"
    r = server.client.request(method, path, headers=headers, **kw)
    assert r.status_code < 500, (r.status_code, r.text)
    return r


def manifest_of(seg):
    meta = seg.meta()
    files = list(meta["files"])
    js = seg.json_path
    files.append({"name": js.name, "size": js.stat().st_size,
                  "sha256": hashlib.sha256(js.read_bytes()).hexdigest()})
    return {"files": files}


def uploader(server, token="A", **kw):
    return Uploader(server.url, server.tokens.get(token, token), "A", chunk_bytes=4096, **kw)


def catalogued(server, site="A"):
    r = req(server, "GET", f"{API}/sites/{site}/segments", server.tokens["admin"])
    assert r.status_code == 200
    return {s["name"]: s for s in r.json()["segments"]}


def test_health_needs_no_token(server):
    assert req(server, "GET", f"{API}/health").json()["status"] == "ok"


@pytest.mark.parametrize("headers, needle", [
    ({}, "missing token"),
    ({"Authorization": "Bearer sfx_not-a-token"}, "invalid token"),
    ({"Authorization": "Basic abc"}, "malformed"),
    ({"Authorization": "Bearer " + "x" * 5000}, "invalid token"),
])
def test_missing_wrong_malformed_tokens_get_401(server, headers, needle):
    for method, path in [("GET", f"{API}/sites"),
                         ("PUT", f"{API}/sites/A/segments/s1"),
                         ("POST", f"{API}/sites/A/heartbeat")]:
        r = server.client.request(method, path, headers=headers, json={})
        assert r.status_code == 401 and needle in r.json()["detail"]
        assert r.headers["www-authenticate"] == "Bearer"


def test_token_of_another_site_gets_403(server):
    seg = make_segment(server.data_dir.parent / "n403", 1.8e9)
    r = req(server, "PUT", f"{API}/sites/A/segments/{seg.name}", server.tokens["B"],
            json=manifest_of(seg))
    assert r.status_code == 403 and "site 'B'" in r.json()["detail"]


def test_revoked_token_is_refused_at_once(server):
    tok = server.add_token("R")
    assert req(server, "POST", f"{API}/sites/R/heartbeat", tok, json={"x": 1}).status_code == 200
    listing = subprocess.run([sys.executable, "-m", "skyfix", "server", "tokens", "list",
                              "--data", str(server.data_dir)], capture_output=True, text=True,
                             timeout=60, check=True).stdout
    tid = [ln.split()[0] for ln in listing.splitlines() if " R " in f" {ln} "][-1]
    subprocess.run([sys.executable, "-m", "skyfix", "server", "tokens", "revoke", tid,
                    "--data", str(server.data_dir)], check=True, timeout=60,
                   capture_output=True)
    r = req(server, "POST", f"{API}/sites/R/heartbeat", tok, json={"x": 1})
    assert r.status_code == 401 and "revoked" in r.json()["detail"]
    up = Uploader(server.url, tok, "R")
    with pytest.raises(TransientError):  # AuthError: retried slowly by the agent
        up.heartbeat({})


@pytest.mark.parametrize("path", [
    "/sites/../segments/x", "/sites/%2e%2e/segments/x", "/sites/..%2F..%2Fetc/segments/x",
    "/sites/A/segments/..", "/sites/A/segments/%2e%2e", "/sites/A/segments/a%2F..%2F..%2Fb",
    "/sites/A/segments/.hidden", "/sites/A%00/segments/x", "/sites/A/segments/x%20y",
    "/sites/" + "S" * 65 + "/segments/x", "/sites/A/segments/" + "s" * 97,
    "/sites/A/segments/" + "s" * 5000,
])
def test_path_traversal_and_oversized_names_are_4xx(server, path):
    r = req(server, "PUT", API + path, server.tokens["admin"],
            json={"files": []})
    assert 400 <= r.status_code < 500
    r = req(server, "PUT", API + path + "/files/x.mp4?offset=0", server.tokens["admin"],
            content=b"abc", headers={"X-Chunk-SHA256": hashlib.sha256(b"abc").hexdigest()})
    assert 400 <= r.status_code < 500
    assert not list(server.data_dir.parent.glob("etc*"))


def test_bad_file_names_in_manifest_and_chunks(server):
    seg = make_segment(server.data_dir.parent / "nbad", 1.8e9 + 100)
    m = manifest_of(seg)
    m["files"][0]["name"] = "../../" + m["files"][0]["name"]
    r = req(server, "PUT", f"{API}/sites/A/segments/{seg.name}", server.tokens["A"], json=m)
    assert r.status_code == 400 and "bad file name" in r.json()["detail"]
    good = manifest_of(seg)
    assert req(server, "PUT", f"{API}/sites/A/segments/{seg.name}", server.tokens["A"],
               json=good).status_code == 201
    r = req(server, "PUT", f"{API}/sites/A/segments/{seg.name}/files/..%2Fx.mp4?offset=0",
            server.tokens["A"], content=b"x",
            headers={"X-Chunk-SHA256": hashlib.sha256(b"x").hexdigest()})
    assert 400 <= r.status_code < 500


@pytest.mark.parametrize("body, status, needle", [
    (b"not json", 400, "JSON"),
    (json.dumps({"nofiles": 1}).encode(), 400, "'files'"),
    (json.dumps({"files": [1, 2]}).encode(), 400, "files[0]"),
])
def test_bad_manifests(server, body, status, needle):
    r = req(server, "PUT", f"{API}/sites/A/segments/m1", server.tokens["A"], content=body)
    assert r.status_code == status and needle in r.json()["detail"]


def test_size_limits(server):
    seg = make_segment(server.data_dir.parent / "nsize", 1.8e9 + 200)
    m = manifest_of(seg)
    m["files"][0]["size"] = 2 << 20  # over --max-file-mb 1
    r = req(server, "PUT", f"{API}/sites/A/segments/{seg.name}", server.tokens["A"], json=m)
    assert r.status_code == 413
    r = req(server, "PUT", f"{API}/sites/A/segments/{seg.name}", server.tokens["A"],
            content=b"{" + b" " * (70 << 10) + b"}")
    assert r.status_code == 413
    assert req(server, "PUT", f"{API}/sites/A/segments/{seg.name}", server.tokens["A"],
               json=manifest_of(seg)).status_code in (200, 201)
    big = b"\0" * (65 << 10)  # over --max-chunk-mb 0.0625
    r = req(server, "PUT", f"{API}/sites/A/segments/{seg.name}/files/{seg.name}.mp4?offset=0",
            server.tokens["A"], content=big,
            headers={"X-Chunk-SHA256": hashlib.sha256(big).hexdigest()})
    assert r.status_code == 413
    r = req(server, "PUT", f"{API}/sites/A/segments/{seg.name}/files/{seg.name}.mp4",
            server.tokens["A"], content=b"x")
    assert r.status_code == 400  # no offset


def test_upload_idempotent_and_conflict(server):
    seg = make_segment(server.data_dir.parent / "nidem", 1.8e9 + 300)
    up = uploader(server)
    assert up.upload(seg) == "complete"
    assert up.upload(seg) == "duplicate"
    assert req(server, "POST", f"{API}/sites/A/segments/{seg.name}/complete",
               server.tokens["A"]).json()["new"] is False
    row = catalogued(server)[seg.name]
    assert segment_files_ok(server.data_dir, "A", row["files"])
    assert row["n_frames"] == 20
    # a different segment under the same name is refused, and the original kept
    other = make_segment(server.data_dir.parent / "nidem2", 1.8e9 + 300, n_frames=25)
    assert other.name == seg.name
    with pytest.raises(PermanentError, match="different segment"):
        up.upload(other)
    assert catalogued(server)[seg.name]["n_frames"] == 20


def test_corrupted_chunks_are_refused_and_resent(server):
    seg = make_segment(server.data_dir.parent / "ncorrupt", 1.8e9 + 400, n_frames=60)
    m = manifest_of(seg)
    base = f"{API}/sites/A/segments/{seg.name}"
    assert req(server, "PUT", base, server.tokens["A"], json=m).status_code == 201
    video = (seg.spool / f"{seg.name}.mp4").read_bytes()
    bad = bytearray(video[:1000])
    bad[10] ^= 0xFF
    r = req(server, "PUT", f"{base}/files/{seg.name}.mp4?offset=0", server.tokens["A"],
            content=bytes(bad), headers={"X-Chunk-SHA256": hashlib.sha256(video[:1000]).hexdigest()})
    assert r.status_code == 422 and "corrupted" in r.json()["detail"]
    r = req(server, "PUT", f"{base}/files/{seg.name}.mp4?offset=0", server.tokens["A"],
            content=video[:1000], headers={"X-Chunk-SHA256": "zz"})
    assert r.status_code == 400
    assert req(server, "GET", base, server.tokens["A"]).json()["received"][f"{seg.name}.mp4"] == 0

    class Corrupting(httpx.BaseTransport):
        """Flips a byte in every other chunk on the wire (after its checksum was computed)."""

        def __init__(self):
            self.inner = httpx.HTTPTransport()
            self.n = 0
            self.corrupted = 0

        def handle_request(self, request):
            if request.method == "PUT" and "/files/" in request.url.path:
                self.n += 1
                if self.n % 2 == 1:
                    body = bytearray(request.read())
                    body[len(body) // 2] ^= 0x55
                    request = httpx.Request(request.method, request.url,
                                            headers=request.headers, content=bytes(body))
                    self.corrupted += 1
            return self.inner.handle_request(request)

    t = Corrupting()
    assert uploader(server, transport=t).upload(seg) == "complete"
    assert t.corrupted >= 2
    assert segment_files_ok(server.data_dir, "A", catalogued(server)[seg.name]["files"])


def test_whole_file_checksum_mismatch_is_not_catalogued(server):
    seg = make_segment(server.data_dir.parent / "nsha", 1.8e9 + 500)
    m = manifest_of(seg)
    base = f"{API}/sites/A/segments/{seg.name}"
    m["files"][0]["sha256"] = "0" * 64  # manifest lies about the video
    assert req(server, "PUT", base, server.tokens["A"], json=m).status_code == 201
    for f in m["files"]:
        data = (seg.spool / f["name"]).read_bytes()
        r = req(server, "PUT", f"{base}/files/{f['name']}?offset=0", server.tokens["A"],
                content=data, headers={"X-Chunk-SHA256": hashlib.sha256(data).hexdigest()})
        assert r.status_code == 200
    r = req(server, "POST", f"{base}/complete", server.tokens["A"])
    assert r.status_code == 422 and "SHA-256" in r.json()["detail"]
    assert seg.name not in catalogued(server)
    r = req(server, "PUT", f"{base}/files/x.mp4?offset=0", server.tokens["A"], content=b"")
    assert r.status_code == 400


def test_offset_mismatch_and_resume(server):
    seg = make_segment(server.data_dir.parent / "nresume", 1.8e9 + 600, n_frames=90, size=128)
    m = manifest_of(seg)
    base = f"{API}/sites/A/segments/{seg.name}"
    assert req(server, "PUT", base, server.tokens["A"], json=m).status_code == 201
    video = (seg.spool / f"{seg.name}.mp4").read_bytes()
    half = video[: len(video) // 2]
    assert req(server, "PUT", f"{base}/files/{seg.name}.mp4?offset=0", server.tokens["A"],
               content=half, headers={"X-Chunk-SHA256": hashlib.sha256(half).hexdigest()}
               ).json()["received"] == len(half)
    r = req(server, "PUT", f"{base}/files/{seg.name}.mp4?offset=0", server.tokens["A"],
            content=half, headers={"X-Chunk-SHA256": hashlib.sha256(half).hexdigest()})
    assert r.status_code == 409 and r.json()["received"] == len(half)
    r = req(server, "POST", f"{base}/complete", server.tokens["A"])
    assert r.status_code == 409 and seg.name not in catalogued(server)
    up = uploader(server)
    assert up.upload(seg) == "complete"
    total = sum(f["size"] for f in m["files"])
    assert up.bytes_sent == total - len(half)  # resumed, not restarted


def test_frames_csv_not_matching_video_is_rejected(server):
    seg = make_segment(server.data_dir.parent / "nrows", 1.8e9 + 700)
    fc = seg.spool / f"{seg.name}.frames.csv"
    fc.write_text("\n".join(fc.read_text().splitlines()[:-3]) + "\n")
    meta = seg.meta()
    meta["files"][1].update(size=fc.stat().st_size,
                            sha256=hashlib.sha256(fc.read_bytes()).hexdigest())
    seg.json_path.write_text(json.dumps(meta))
    with pytest.raises(PermanentError, match="rows but"):
        uploader(server).upload(seg)
    assert seg.name not in catalogued(server)


def test_local_corruption_is_detected(server):
    seg = make_segment(server.data_dir.parent / "nlocal", 1.8e9 + 800)
    v = seg.spool / f"{seg.name}.mp4"
    data = bytearray(v.read_bytes())
    data[100] ^= 1
    v.write_bytes(bytes(data))
    with pytest.raises(CorruptLocalError):
        uploader(server).upload(seg)
    assert seg.name not in catalogued(server)


def test_network_errors_are_transient():
    up = Uploader(f"http://127.0.0.1:{free_port()}", "t", "A", timeout_s=2)
    with pytest.raises(TransientError, match="ConnectError"):
        up.heartbeat({})


def test_heartbeat_calibration_listing_and_gaps(server):
    tok = server.tokens["A"]
    r = req(server, "POST", f"{API}/sites/A/heartbeat", tok,
            json={"queue_length": 3, "disk_free_bytes": 123, "interval_s": 60})
    assert r.status_code == 200
    assert req(server, "POST", f"{API}/sites/A/heartbeat", tok, content=b"[1]").status_code == 400
    h = req(server, "GET", f"{API}/sites/A/health", tok).json()["heartbeats"]
    assert h[0]["queue_length"] == 3
    cam = ('model = "equidistant"\npx_per_deg = 4.8\ncenter_px = [32.0, 32.0]\n'
           'width_px = 64\nheight_px = 64\nheading_deg = 0.0\n')
    r = req(server, "PUT", f"{API}/sites/A/calibration", tok,
            json={"lat_deg": 52.0, "lon_deg": 4.0, "alt_m": 5.0, "camera_toml": cam})
    assert r.status_code == 200
    r = req(server, "PUT", f"{API}/sites/A/calibration", tok,
            json={"lat_deg": 52.0, "lon_deg": 4.0, "alt_m": 5.0,
                  "camera_toml": cam.replace("4.8", "-4.8")})
    assert r.status_code == 400 and "px_per_deg" in r.json()["detail"]
    r = req(server, "PUT", f"{API}/sites/A/calibration", tok, json={"lat_deg": 95})
    assert r.status_code == 400 and "lat_deg" in r.json()["detail"]
    assert req(server, "GET", f"{API}/sites/A/calibration", tok).json()["camera_toml"] == cam
    sites = {s["site"]: s for s in req(server, "GET", f"{API}/sites", tok).json()["sites"]}
    assert sites["A"]["calibrated"] and sites["A"]["health"]["queue_length"] == 3
    assert sites["A"]["stale"] is False and sites["B"]["stale"] is True
    # two segments 10 s apart with ~0.7 s of video each: gaps between and at the ends
    up = Uploader(server.url, server.tokens["admin"], "G", chunk_bytes=4096)
    segs = [make_segment(server.data_dir.parent / f"ngap{i}", 1.85e9 + 10 * i) for i in (0, 1)]
    for seg in segs:
        assert up.upload(seg) == "complete"
    segs = sorted(catalogued(server, "G").values(), key=lambda s: s["t_start_unix_s"])
    assert len(segs) == 2
    t0, t1 = segs[0]["t_start_unix_s"], segs[1]["t_start_unix_s"]
    gaps = req(server, "GET", f"{API}/sites/G/gaps", tok,
               params={"from": t0 - 5, "to": t1 + 0.1, "min_gap_s": 1.0}).json()["gaps"]
    assert len(gaps) == 2
    assert gaps[0]["t_start_unix_s"] == t0 - 5 and gaps[0]["t_end_unix_s"] == t0
    assert gaps[1]["t_start_unix_s"] == segs[0]["t_end_unix_s"]
    assert gaps[1]["t_end_unix_s"] == t1
    r = req(server, "GET", f"{API}/sites/A/gaps", tok, params={"from": "yesterday"})
    assert r.status_code == 400
    name = segs[0]["name"]
    r = req(server, "GET", f"{API}/sites/G/segments/{name}/files/{name}.frames.csv", tok)
    assert r.status_code == 200 and r.text.startswith("frame_index,t_unix_s")


def test_cli_tokens_sites_export_errors(tmp_path, capsys):
    from skyfix.cli import main

    data = str(tmp_path / "data")
    assert main(["server", "tokens", "add", "A", "--data", data]) == 0
    token = capsys.readouterr().out.strip()
    assert token.startswith("sfx_")
    assert main(["server", "tokens", "add", "../x", "--data", data]) == 2
    assert "SITE" in capsys.readouterr().err
    assert main(["server", "--data", data, "tokens", "list"]) == 0
    listing = capsys.readouterr().out
    assert token not in listing and " A " in listing and "active" in listing
    from skyfix.server.catalogue import hash_token, open_catalogue
    cat = open_catalogue(data)
    assert cat.lookup_token(token).site == "A"
    stored = cat.query("SELECT token_hash FROM tokens")
    assert stored == [(hash_token(token),)]  # only the hash is stored
    cat.close()
    assert main(["server", "tokens", "revoke", "site:A", "--data", data]) == 0
    assert main(["server", "tokens", "revoke", "nope", "--data", data]) == 2
    cam = tmp_path / "camera.toml"
    cam.write_text('model = "equidistant"\npx_per_deg = 4.8\nwidth_px = 960\n'
                   'height_px = 960\nheading_deg = 10.0\n')
    assert main(["server", "sites", "register", "A", "--lat-deg", "52", "--lon-deg", "4",
                 "--alt-m", "1", "--camera", str(cam), "--data", data]) == 0
    assert main(["server", "sites", "register", "A", "--lat-deg", "99", "--lon-deg", "4",
                 "--alt-m", "1", "--data", data]) == 2
    capsys.readouterr()
    assert main(["server", "sites", "list", "--data", data]) == 0
    assert "A: 0 segments" in capsys.readouterr().out
    assert main(["server", "export", "--data", data, "--from", "2026-12-12T00:00:00Z",
                 "--to", "2026-12-13T00:00:00Z", "-o", str(tmp_path / "s")]) == 2
    assert "no complete segments" in capsys.readouterr().err
    assert main(["server", "export", "--data", data, "--from", "noon", "--to", "1",
                 "-o", str(tmp_path / "s")]) == 2
    assert "--from" in capsys.readouterr().err
    assert main(["server", "tokens", "list"]) == 2 or "SKYFIX_DATA" in __import__("os").environ


@pytest.mark.filterwarnings("ignore:Using .httpx. with .starlette.testclient.")
def test_public_read_opens_reads_only_and_create_app_takes_routers(tmp_path):
    from fastapi import APIRouter, Depends
    from fastapi.testclient import TestClient

    from skyfix.server.app import create_app
    from skyfix.server.auth import get_server, require_writer

    extra = APIRouter()

    @extra.get("/api/v1/extra")
    def extra_endpoint(server=Depends(get_server), token=Depends(require_writer)):
        return {"data_dir": str(server.data_dir), "site": token.site}

    app = create_app(tmp_path / "d", public_read=True, extra_routers=[extra])
    with TestClient(app) as c:
        assert c.get(f"{API}/sites").status_code == 200
        assert c.get(f"{API}/sites", headers={"Authorization": "Bearer bad"}).status_code == 401
        assert c.post(f"{API}/sites/A/heartbeat", json={}).status_code == 401
        assert c.get("/api/v1/extra").status_code == 401
        tok = app.state.skyfix.catalogue.add_token("site", "A")[1]
        r = c.get("/api/v1/extra", headers={"Authorization": f"Bearer {tok}"})
        assert r.status_code == 200 and r.json()["site"] == "A"
