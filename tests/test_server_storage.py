"""The upload state machine without a web server: what a crash leaves is cleaned up."""

import hashlib

from skyfix.node.segment import SegmentWriter, Spool
from skyfix.node.sources import SyntheticSource
from skyfix.server.catalogue import open_catalogue
from skyfix.server.storage import Storage


def _segment(root, t0=1.8e9, n_frames=12):
    spool = Spool(root)
    src = SyntheticSource(48, 48, 30.0, realtime=False, seed=3, start_unix_s=t0)
    f = src.read()
    w = SegmentWriter(spool.dir, "A", f.t_host_unix_s, 48, 48, 30.0)
    for _ in range(n_frames):
        w.add(f.image, f.t_host_unix_s)
        f = src.read()
    return w.close()


def _upload(storage, seg):
    files = seg.files()
    manifest = {"files": [{"name": p.name, "size": p.stat().st_size,
                           "sha256": hashlib.sha256(p.read_bytes()).hexdigest()}
                          for p in files]}
    status, _ = storage.start("A", seg.name, manifest)
    assert status == 201
    for p, f in zip(files, manifest["files"]):
        storage.write_chunk("A", seg.name, p.name, 0, p.read_bytes(), f["sha256"])
    assert storage.complete("A", seg.name)["new"] is True
    return manifest


def test_a_crash_after_cataloguing_leaves_no_upload_folder(tmp_path):
    # the server killed between the catalogue commit and removing incoming/SITE/NAME (seen
    # in tests/test_server_e2e.py's kill mid-upload): the folder stayed for good
    data = tmp_path / "data"
    cat = open_catalogue(data)
    storage = Storage(data, cat)
    seg = _segment(tmp_path / "node")
    manifest = _upload(storage, seg)
    up = data / "incoming" / "A" / seg.name
    assert not up.exists()

    def leftover():
        up.mkdir(parents=True)
        (up / "manifest.json").write_text('{"files": []}')

    # the node, which never heard "complete", sends the manifest again
    leftover()
    status, answer = storage.start("A", seg.name, manifest)
    assert (status, answer["state"]) == (200, "complete") and not up.exists()
    # ... or only asks to complete
    leftover()
    assert storage.complete("A", seg.name)["new"] is False and not up.exists()
    # ... or never comes back: a restarted server removes it; an unfinished upload stays
    leftover()
    other = data / "incoming" / "A" / "not-catalogued"
    other.mkdir()
    (other / "manifest.json").write_text('{"files": []}')
    Storage(data, cat)
    assert not up.exists() and (other / "manifest.json").exists()
    cat.close()
