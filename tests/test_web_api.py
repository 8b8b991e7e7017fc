"""The web page's JSON endpoints (skyfix.server.web) through FastAPI's TestClient: tokens,
names, node status, run views in the paper's two frames, crops and concurrent labelling."""

import base64
import hashlib
import re
import shutil
import threading
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("fastapi")
from fastapi.testclient import TestClient  # noqa: E402

from skyfix.server.app import create_app  # noqa: E402
from skyfix.server.catalogue import open_catalogue  # noqa: E402
from skyfix.server.web import STATIC_DIR  # noqa: E402
from skyfix.server.web.demo import DEMO_ORIGIN, SITES_ENU, make_demo_data  # noqa: E402
from skyfix.server.web.labels import LabelConflict, LabelStore  # noqa: E402

RUN = "approach"
N_POINTS, N_CROPS = 40, 16


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("web") / "data"
    make_demo_data(root, run_name=RUN, n_points=N_POINTS, n_crops=N_CROPS)
    cat = open_catalogue(root)
    tokens = {"admin": cat.add_token("admin", None, "ops")[1],
              "A": cat.add_token("site", "A")[1],
              "user": cat.add_token("user", None, "alice")[1]}
    tid, tokens["revoked"] = cat.add_token("user", None, "bob")
    cat.revoke_token(tid)
    cat.close()
    return root, tokens


@pytest.fixture(scope="module")
def client(data):
    root, tokens = data
    with TestClient(create_app(root)) as c:
        c.tokens = tokens
        c.root = root
        yield c


@pytest.fixture(scope="module")
def public(data):
    root, tokens = data
    with TestClient(create_app(root, public_read=True)) as c:
        c.tokens = tokens
        yield c


def H(token):
    return {"Authorization": f"Bearer {token}"}


READS = ["/api/v1/nodes", "/api/v1/surveys", "/api/v1/runs", f"/api/v1/runs/{RUN}",
         f"/api/v1/runs/{RUN}/files/trajectory.csv", f"/api/v1/runs/{RUN}/crops",
         f"/api/v1/runs/{RUN}/crops/A.10000000.png", f"/api/v1/runs/{RUN}/labels"]


# --- the page ------------------------------------------------------------------------

@pytest.mark.parametrize("path", ["/", "/web", "/web/", "/web/static/app.js",
                                  "/web/static/style.css"])
def test_page_needs_no_token(client, path):
    r = client.get(path)
    assert r.status_code == 200
    assert r.headers["content-type"].split(";")[0] in ("text/html", "text/javascript",
                                                       "text/css")


def test_page_references_only_its_own_assets(client):
    html = client.get("/").text
    refs = re.findall(r'(?:src|href)="([^"#]+)"', html)
    assert "/web/static/app.js" in refs and "/web/static/style.css" in refs
    for ref in refs:
        if ref == "data:,":                      # the empty favicon: no request at all
            continue
        assert ref.startswith("/web/static/"), ref
        assert client.get(ref).status_code == 200
    # offline: no URL to anywhere in any shipped asset (the SVG namespace is a name, not a fetch)
    for f in STATIC_DIR.iterdir():
        text = f.read_text(encoding="utf-8").replace("http://www.w3.org/2000/svg", "")
        assert not re.search(r"https?://|//[a-z0-9.-]+\.[a-z]{2,}/", text), f.name


@pytest.mark.parametrize("name", ["..%2Fapi.py", ".hidden.js", "nope.js", "index.py"])
def test_static_refuses_other_files(client, name):
    assert client.get(f"/web/static/{name}").status_code == 404


def test_web_info_and_whoami(client):
    info = client.get("/api/v1/web/info").json()
    assert info["public_read"] is False and info["labels"] == ["aircraft", "other"]
    assert client.get("/api/v1/whoami").status_code == 401
    w = client.get("/api/v1/whoami", headers=H(client.tokens["user"])).json()
    assert (w["role"], w["label"], w["site"]) == ("user", "alice", None)
    r = client.get("/api/v1/whoami", headers=H(client.tokens["revoked"]))
    assert r.status_code == 401 and "revoked" in r.json()["detail"]


# --- tokens on every endpoint the page reads ------------------------------------------

@pytest.mark.parametrize("path", READS)
@pytest.mark.parametrize("headers, needle", [
    ({}, "missing token"),
    ({"Authorization": "Bearer sfx_not-a-token"}, "invalid token"),
    ({"Authorization": "Token abc"}, "malformed"),
    ({"Authorization": "Bearer "}, "malformed"),
])
def test_reads_refuse_missing_and_bad_tokens(client, path, headers, needle):
    r = client.get(path, headers=headers)
    assert r.status_code == 401, (path, r.status_code, r.text)
    assert needle in r.json()["detail"]


@pytest.mark.parametrize("path", READS)
def test_reads_refuse_revoked_token(client, path):
    r = client.get(path, headers=H(client.tokens["revoked"]))
    assert r.status_code == 401 and "revoked" in r.json()["detail"]


@pytest.mark.parametrize("path", READS)
@pytest.mark.parametrize("who", ["admin", "A", "user"])
def test_reads_with_any_valid_token(client, path, who):
    assert client.get(path, headers=H(client.tokens[who])).status_code == 200


@pytest.mark.parametrize("path", READS)
def test_public_read_opens_reads_but_checks_a_sent_token(public, path):
    assert public.get(path).status_code == 200
    assert public.get(path, headers={"Authorization": "Bearer sfx_bad"}).status_code == 401


def test_public_read_never_opens_writes(public):
    url = f"/api/v1/runs/{RUN}/labels/A.10000000"
    r = public.put(url, json={"label": "aircraft"})
    assert r.status_code == 401 and "missing token" in r.json()["detail"]
    assert public.put(url, json={"label": "aircraft"},
                      headers={"Authorization": "Bearer sfx_bad"}).status_code == 401
    assert public.delete(url).status_code == 401
    assert public.put(url, json={"label": "aircraft"},
                      headers=H(public.tokens["revoked"])).status_code == 401


def test_user_token_cannot_upload(client):
    """A labeller's token (role user) reads and labels, but uploads nothing."""
    r = client.post("/api/v1/sites/A/heartbeat", json={"queue_length": 0},
                    headers=H(client.tokens["user"]))
    assert r.status_code == 403


# --- nodes ---------------------------------------------------------------------------

def test_nodes_status(client):
    d = client.get("/api/v1/nodes", headers=H(client.tokens["admin"])).json()
    s = {x["site"]: x for x in d["sites"]}
    assert set(s) == {"A", "B", "C"}
    assert not s["A"]["stale"] and not s["B"]["stale"] and s["C"]["stale"]
    assert s["C"]["heartbeat_age_s"] == pytest.approx(7200, abs=600)
    assert (s["A"]["queue_length"], s["B"]["queue_length"], s["C"]["queue_length"]) == (0, 3, 41)
    assert s["A"]["clock_offset_s"] == pytest.approx(0.0012)
    assert s["A"]["clock_synchronized"] is True and s["C"]["clock_synchronized"] is None
    assert s["A"]["disk_free_fraction"] == pytest.approx(20 / 32)
    assert s["B"]["cpu_temperature_c"] == 63.0
    assert (s["A"]["segments_window"], s["B"]["segments_window"]) == (6, 4)
    # gaps and segments tile the window: covered time = sum of segment spans
    t0, t1 = d["window_start_unix_s"], d["window_end_unix_s"]
    for site in ("A", "B"):
        segs = client.get(f"/api/v1/sites/{site}/segments",
                          headers=H(client.tokens["admin"])).json()["segments"]
        cov = sum(x["t_end_unix_s"] - x["t_start_unix_s"] for x in segs)
        gap = sum(g["duration_s"] for g in s[site]["gaps"])
        assert cov + gap == pytest.approx(t1 - t0, abs=1e-3)
        assert s[site]["coverage_fraction"] == pytest.approx(cov / (t1 - t0), rel=1e-6)
        assert len(s[site]["gaps"]) == len(segs) + 1       # before, between, after
        for g in s[site]["gaps"]:
            for x in segs:
                assert g["t_end_unix_s"] <= x["t_start_unix_s"] + 1e-6 or \
                    g["t_start_unix_s"] >= x["t_end_unix_s"] - 1e-6
    assert s["C"]["coverage_fraction"] == 0.0 and len(s["C"]["gaps"]) == 1


def test_nodes_bad_parameters(client):
    r = client.get("/api/v1/nodes?hours=-1", headers=H(client.tokens["admin"]))
    assert r.status_code == 400
    r = client.get("/api/v1/nodes?hours=soon", headers=H(client.tokens["admin"]))
    assert r.status_code == 400


# --- surveys and runs ----------------------------------------------------------------

def test_surveys_and_runs_lists(client):
    sv = client.get("/api/v1/surveys", headers=H(client.tokens["A"])).json()["surveys"]
    assert [s["name"] for s in sv] == ["morning"] and sv[0]["sites"] == ["A", "B"]
    runs = client.get("/api/v1/runs", headers=H(client.tokens["A"])).json()["runs"]
    r = next(x for x in runs if x["name"] == RUN)
    assert (r["n_points"], r["n_tracks"]) == (N_POINTS, 1)
    assert {"trajectory.csv", "trajectory.geojson", "trajectory.kml", "report.html",
            "compare.json"} <= set(r["files"])
    assert r["compare"]["icao"] == "4ca123"


def test_run_view_runway_frame(client):
    v = client.get(f"/api/v1/runs/{RUN}", headers=H(client.tokens["A"])).json()
    traj = pd.read_csv(client.root / "runs" / RUN / "trajectory.csv")
    assert v["n_points"] == N_POINTS and len(v["tracks"]) == 1
    t = v["tracks"][0]
    assert len(t["x_m"]) == len(t["z_m"]) == len(t["sigma_v_m"]) == N_POINTS
    assert v["frame"]["kind"] == "runway" and v["frame"]["heading_deg"] == pytest.approx(80)
    np.testing.assert_allclose(t["x_m"], traj.x_rwy_m, atol=0.01)
    np.testing.assert_allclose(t["y_m"], traj.y_rwy_m, atol=0.01)
    np.testing.assert_allclose(t["z_m"], traj.z_rwy_m, atol=0.01)
    np.testing.assert_allclose(t["sigma_v_m"], traj.sigma_up_m, atol=0.01)
    np.testing.assert_allclose(t["sigma_h_m"], np.hypot(traj.sigma_east_m, traj.sigma_north_m),
                               atol=0.01)
    sites = {s["name"]: s for s in v["sites"]}
    for k, enu in SITES_ENU.items():
        assert [sites[k]["east_m"], sites[k]["north_m"], sites[k]["up_m"]] == \
            pytest.approx(list(enu), abs=0.01)
    a = v["adsb"]
    assert a["source"] == "compare_adsb.csv" and a["n"] >= 15
    assert len(a["x_m"]) == a["n"]


def _copy_run(root, src, name, keep=("trajectory.csv",), drop_cols=()):
    d = root / "runs" / name
    d.mkdir(parents=True, exist_ok=True)
    for f in keep:
        shutil.copy(root / "runs" / src / f, d / f)
    if drop_cols:
        df = pd.read_csv(d / "trajectory.csv").drop(columns=list(drop_cols))
        df.to_csv(d / "trajectory.csv", index=False)
    return d


def test_run_view_recovers_runway_and_origin_without_compare(client):
    """No compare.json, no survey: the runway frame is fitted from the x_rwy_m columns and
    the ENU origin from lat/lon/alt, so the sites' registered positions land where they are."""
    _copy_run(client.root, RUN, "plain")
    v = client.get("/api/v1/runs/plain", headers=H(client.tokens["A"])).json()
    assert v["frame"]["kind"] == "runway"
    assert v["frame"]["heading_deg"] == pytest.approx(80.0, abs=1e-3)
    o = v["frame"]["origin"]
    # trajectory.csv keeps 0.1 mm: the origin comes back to a millimetre
    assert (o["lat_deg"], o["lon_deg"]) == pytest.approx(DEMO_ORIGIN[:2], abs=1e-8)
    assert o["alt_m"] == pytest.approx(DEMO_ORIGIN[2], abs=1e-3)
    sites = {s["name"]: s for s in v["sites"]}
    assert set(sites) >= {"A", "B"}
    for k, enu in SITES_ENU.items():
        assert [sites[k]["east_m"], sites[k]["north_m"], sites[k]["up_m"]] == \
            pytest.approx(list(enu), abs=0.05)
    assert v["adsb"] is None and v["compare"] is None


def test_run_view_enu_with_adsb_csv(client):
    """No runway columns: east/north plane and a distance along the motion; an adsb.csv in
    the run folder is drawn beside the path."""
    d = _copy_run(client.root, RUN, "enu", drop_cols=("x_rwy_m", "y_rwy_m", "z_rwy_m"))
    traj = pd.read_csv(d / "trajectory.csv")
    pd.DataFrame({"t_unix_s": traj.t_unix_s, "icao": "abc123", "lat_deg": traj.lat_deg,
                  "lon_deg": traj.lon_deg, "alt_m": traj.alt_m + 5.0}).to_csv(
        d / "adsb.csv", index=False)
    v = client.get("/api/v1/runs/enu", headers=H(client.tokens["A"])).json()
    assert v["frame"]["kind"] == "enu"
    assert v["frame"]["heading_deg"] == pytest.approx(80.0, abs=1.0)   # the flight's course
    x = np.asarray(v["tracks"][0]["x_m"])
    assert np.all(np.diff(x) > 0)                          # distance grows along the flight
    assert x[-1] - x[0] == pytest.approx(1500.0, abs=10)
    a = v["adsb"]
    assert a["source"] == "adsb.csv" and a["n"] == N_POINTS
    np.testing.assert_allclose(np.asarray(a["up_m"]) - traj.up_m, 5.0, atol=0.05)
    # sigma_m is used when there are no per-axis sigmas
    d2 = _copy_run(client.root, RUN, "nosig", drop_cols=("sigma_east_m", "sigma_north_m",
                                                          "sigma_up_m"))
    v2 = client.get("/api/v1/runs/nosig", headers=H(client.tokens["A"])).json()
    np.testing.assert_allclose(v2["tracks"][0]["sigma_v_m"],
                               pd.read_csv(d2 / "trajectory.csv").sigma_m, atol=0.01)
    assert "3D" in v2["sigma_kind"]


def test_run_bad_input_is_a_clear_4xx(client):
    h = H(client.tokens["A"])
    assert client.get("/api/v1/runs/nope", headers=h).status_code == 404
    r = client.get("/api/v1/runs/bad.name", headers=h)
    assert r.status_code == 400 and "bad run name" in r.json()["detail"]
    assert client.get("/api/v1/runs/..%2F..%2Fetc", headers=h).status_code in (400, 404)
    d = client.root / "runs" / "broken"
    d.mkdir(parents=True, exist_ok=True)
    (d / "trajectory.csv").write_text("track_id,t_unix_s\n1,2\n")
    r = client.get("/api/v1/runs/broken", headers=h)
    assert r.status_code == 422 and "missing columns" in r.json()["detail"]
    runs = client.get("/api/v1/runs", headers=h).json()["runs"]
    assert any(x["name"] == "broken" for x in runs)       # listed, not a 500


def test_run_files(client):
    h = H(client.tokens["A"])
    d = client.root / "runs" / RUN
    for f in ("trajectory.csv", "trajectory.geojson", "trajectory.kml", "report.html",
              "compare.json"):
        r = client.get(f"/api/v1/runs/{RUN}/files/{f}", headers=h)
        assert r.status_code == 200 and r.content == (d / f).read_bytes(), f
    assert "attachment" in client.get(f"/api/v1/runs/{RUN}/files/trajectory.kml",
                                      headers=h).headers["content-disposition"]
    for bad in ("survey.toml", "..%2Fcatalogue.sqlite", "detect"):
        assert client.get(f"/api/v1/runs/{RUN}/files/{bad}", headers=h).status_code == 404
    assert client.get("/api/v1/runs/plain/files/report.html", headers=h).status_code == 404


# --- crops and labels ----------------------------------------------------------------

def test_crops_list_and_png(client):
    import cv2
    import pyarrow.parquet as pq

    h = H(client.tokens["A"])
    d = client.get(f"/api/v1/runs/{RUN}/crops?limit=100&images=true", headers=h).json()
    assert d["total"] == N_CROPS and len(d["crops"]) == N_CROPS
    tab = pd.concat([pq.read_table(p).to_pandas() for p in
                     sorted((client.root / "runs" / RUN / "detect").glob("*/*.parquet"))])
    by_id = {f"{r.site}.{r.det_id}": r.crop_png for r in tab.itertuples()}
    assert {c["crop_id"] for c in d["crops"]} == set(by_id)
    for c in d["crops"]:
        png = base64.b64decode(c["png_b64"])
        assert png == by_id[c["crop_id"]]
        assert cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).shape == (24, 24, 3)
    # one track's crops side by side, untracked (-1) ones last within a site
    for site in ("A", "B"):
        tr = [c["track_id"] for c in d["crops"] if c["site"] == site]
        assert tr == sorted(tr, key=lambda x: (x < 0, x))
    r = client.get(f"/api/v1/runs/{RUN}/crops/A.10000000.png", headers=h)
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.content == by_id["A.10000000"]
    page = client.get(f"/api/v1/runs/{RUN}/crops?offset=10&limit=4", headers=h).json()
    assert [c["crop_id"] for c in page["crops"]] == [c["crop_id"] for c in d["crops"][10:14]]
    assert "png_b64" not in page["crops"][0]
    assert client.get(f"/api/v1/runs/{RUN}/crops/A.99.png", headers=h).status_code == 404
    assert client.get(f"/api/v1/runs/{RUN}/crops/A..1.png", headers=h).status_code == 400
    assert client.get(f"/api/v1/runs/{RUN}/crops?limit=0", headers=h).status_code == 400


def test_crops_from_a_png_folder(client):
    import cv2

    d = client.root / "runs" / "loose"
    (d / "crops").mkdir(parents=True, exist_ok=True)
    img = np.zeros((10, 10, 3), np.uint8)
    for k in range(3):
        img[:] = 40 * k
        (d / "crops" / f"c{k}.png").write_bytes(cv2.imencode(".png", img)[1].tobytes())
    (d / "crops" / "bad name.png").write_bytes(b"x")
    h = H(client.tokens["user"])
    c = client.get("/api/v1/runs/loose/crops", headers=h).json()
    assert [x["crop_id"] for x in c["crops"]] == ["png.c0", "png.c1", "png.c2"]
    r = client.put("/api/v1/runs/loose/labels/png.c1", json={"label": "other"}, headers=h)
    assert r.status_code == 200
    assert (client.root / "labels" / "other" / "loose__png.c1.png").read_bytes() == \
        (d / "crops" / "c1.png").read_bytes()


def test_label_write_move_undo(client):
    h = H(client.tokens["user"])
    labels = client.root / "labels"
    url = f"/api/v1/runs/{RUN}/labels/B.10000001"
    png = client.get(f"/api/v1/runs/{RUN}/crops/B.10000001.png", headers=h).content
    r = client.put(url, json={"label": "aircraft"}, headers=h)
    assert r.status_code == 200, r.text
    row = r.json()
    assert (row["label"], row["rev"], row["previous"]) == ("aircraft", 1, None)
    assert row["user"].startswith("user:alice")
    f_air = labels / "aircraft" / f"{RUN}__B.10000001.png"
    f_oth = labels / "other" / f"{RUN}__B.10000001.png"
    assert f_air.read_bytes() == png and not f_oth.exists()
    # relabel: the file moves, last write wins
    r = client.put(url, json={"label": "other"}, headers=H(client.tokens["admin"]))
    assert r.json()["rev"] == 2 and r.json()["previous"] == "aircraft"
    assert f_oth.read_bytes() == png and not f_air.exists()
    # a conditional change against a stale revision is refused, nothing changes
    r = client.put(url, json={"label": "aircraft", "if_rev": 1}, headers=h)
    assert r.status_code == 409 and r.json()["current"]["label"] == "other"
    assert f_oth.exists() and not f_air.exists()
    r = client.delete(url + "?if_rev=1", headers=h)
    assert r.status_code == 409 and f_oth.exists()
    # undo at the right revision
    r = client.delete(url + "?if_rev=2", headers=h)
    assert r.status_code == 200 and r.json()["deleted"]["label"] == "other"
    assert not f_oth.exists() and not f_air.exists()
    assert client.delete(url, headers=h).status_code == 404
    listed = client.get(f"/api/v1/runs/{RUN}/labels", headers=h).json()["labels"]
    assert "B.10000001" not in listed


@pytest.mark.parametrize("body, status, needle", [
    ({"label": "bird"}, 400, "expected one of"),
    ({}, 400, "expected one of"),
    (["aircraft"], 400, "JSON object"),
    ({"label": "aircraft", "if_rev": -1}, 400, "if_rev"),
    ({"label": "aircraft", "if_rev": "1"}, 400, "if_rev"),
])
def test_label_bad_bodies(client, body, status, needle):
    r = client.put(f"/api/v1/runs/{RUN}/labels/A.10000002", json=body,
                   headers=H(client.tokens["user"]))
    assert r.status_code == status and needle in r.json()["detail"]


def test_label_refuses_bad_tokens_and_names(client):
    url = f"/api/v1/runs/{RUN}/labels/A.10000002"
    body = {"label": "aircraft"}
    assert client.put(url, json=body).status_code == 401
    assert client.put(url, json=body, headers={"Authorization": "Bearer sfx_x"}).status_code == 401
    assert client.put(url, json=body, headers=H(client.tokens["revoked"])).status_code == 401
    assert client.delete(url).status_code == 401
    h = H(client.tokens["user"])
    assert client.put(f"/api/v1/runs/{RUN}/labels/A.424242", json=body,
                      headers=h).status_code == 404
    assert client.put(f"/api/v1/runs/{RUN}/labels/..%2Fx", json=body,
                      headers=h).status_code in (400, 404)
    assert client.put("/api/v1/runs/nope/labels/A.10000002", json=body,
                      headers=h).status_code == 404
    assert not any((client.root / "labels" / "aircraft").glob(f"{RUN}__A.10000002*"))


def test_labels_are_what_skyfix_train_reads(client):
    from skyfix.identify.train import load_crop_dir

    h = H(client.tokens["user"])
    crops = client.get(f"/api/v1/runs/{RUN}/crops?limit=100", headers=h).json()["crops"]
    for k, c in enumerate(crops):
        lab = "aircraft" if k % 3 else "other"
        assert client.put(f"/api/v1/runs/{RUN}/labels/{c['crop_id']}", json={"label": lab},
                          headers=h).status_code == 200
    d = client.get(f"/api/v1/runs/{RUN}/crops?limit=100&unlabelled=true", headers=h).json()
    assert d["crops"] == [] and d["labelled"] >= N_CROPS
    x, y, files = load_crop_dir(client.root / "labels")
    mine = [(f, lab) for f, lab in zip(files, y) if f.name.startswith(f"{RUN}__")]
    assert len(mine) == N_CROPS
    want = {f"{RUN}__{c['crop_id']}.png": int(k % 3 != 0) for k, c in enumerate(crops)}
    assert {f.name: int(lab) for f, lab in mine} == want
    assert x.shape[1] == 3


# --- the label store under concurrency -----------------------------------------------

def test_concurrent_labelling_loses_nothing(tmp_path):
    """Eight writers (two stores: two server processes) label the same 12 crops at once;
    every change is counted in the revision, and each crop ends with exactly one file, in
    the folder of its last label."""
    stores = [LabelStore(tmp_path / "labels"), LabelStore(tmp_path / "labels")]
    crops = [f"A.{k}" for k in range(12)]
    png = {c: hashlib.sha256(c.encode()).digest() for c in crops}
    n_each = 15
    errors = []

    def work(w):
        rng = np.random.default_rng(w)
        try:
            for _ in range(n_each):
                c = crops[int(rng.integers(len(crops)))]
                lab = "aircraft" if rng.random() < 0.5 else "other"
                stores[w % 2].set("r", c, lab, png[c], f"w{w}")
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(w,)) for w in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    rows = stores[0].labels("r")
    assert sum(r["rev"] for r in rows.values()) == 8 * n_each     # no update lost
    for c, r in rows.items():
        here = [lab for lab in ("aircraft", "other")
                if (tmp_path / "labels" / lab / f"r__{c}.png").exists()]
        assert here == [r["label"]], (c, here, r)
        assert (tmp_path / "labels" / r["label"] / f"r__{c}.png").read_bytes() == png[c]
    assert not list((tmp_path / "labels").glob("*/.*.tmp"))
    # conditional undo loses to a newer write
    r0 = stores[0].set("r", "A.0", "other", png["A.0"], "x")
    stores[1].set("r", "A.0", "aircraft", png["A.0"], "y")
    with pytest.raises(LabelConflict):
        stores[0].delete("r", "A.0", if_rev=r0["rev"])
    assert stores[0].get("r", "A.0")["label"] == "aircraft"
    for s in stores:
        s.close()


def test_store_repairs_files_after_a_crash(tmp_path):
    s = LabelStore(tmp_path / "labels")
    s.set("r", "A.1", "aircraft", b"png1", "u")
    s.set("r", "A.2", "other", b"png2", "u")
    s.close()
    (tmp_path / "labels" / "aircraft" / "r__A.1.png").unlink()            # lost file
    (tmp_path / "labels" / "aircraft" / "r__A.2.png").write_bytes(b"png2")  # stale copy
    (tmp_path / "labels" / "other" / ".r__A.3.png.1.2.tmp").write_bytes(b"half")
    s = LabelStore(tmp_path / "labels")
    assert (tmp_path / "labels" / "aircraft" / "r__A.1.png").read_bytes() == b"png1"
    assert not (tmp_path / "labels" / "aircraft" / "r__A.2.png").exists()
    assert (tmp_path / "labels" / "other" / "r__A.2.png").read_bytes() == b"png2"
    assert not list((tmp_path / "labels").glob("*/.*.tmp"))
    s.close()


def test_cli_makes_user_tokens(tmp_path, capsys):
    """``skyfix server tokens add NAME --user``: a token that reads and labels, never uploads."""
    from skyfix.cli import main

    data = tmp_path / "data"
    assert main(["server", "tokens", "add", "carol", "--user", "--data", str(data)]) == 0
    token = capsys.readouterr().out.strip().splitlines()[-1]
    cat = open_catalogue(data)
    info = cat.lookup_token(token)
    cat.close()
    assert (info.role, info.site, info.label) == ("user", None, "carol")
    with TestClient(create_app(data)) as c:
        assert c.get("/api/v1/whoami", headers=H(token)).json()["role"] == "user"
        assert c.post("/api/v1/sites/carol/heartbeat", json={},
                      headers=H(token)).status_code == 403
