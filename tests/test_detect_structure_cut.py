"""An aircraft passing a static block joined to it: ``DetectConfig.structure_cut``."""

import cv2
import numpy as np
import pytest

from skyfix.detect.config import DetectConfig
from skyfix.detect.core import FrameDetector
from skyfix.errors import ConfigError

W = H = 320


def _run(structure_cut: bool, *, block: bool = True, crown: bool = False,
         frames: range = range(100, 130)):
    """A 40 x 6 px dark object (-40 grey on a 150 sky) flying right 1.2 px/frame along the
    top of a dark textured block (a roof or a tree block, 80 x 14 px, -45 grey) that stands
    on the masked ground; mode "lag" with its defaults (30 / 90 frames). ``crown``: a
    swaying crown (10 x 12 px, its texture redrawn every frame) on the block's right end.
    Returns per frame of ``frames`` (truth centroid u, v; the nearest blob or None)."""
    rng = np.random.default_rng(3)
    sky = np.full((H, W), 150.0)
    mask = np.zeros((H, W), np.uint8)
    cv2.circle(mask, (W // 2, H // 2), 155, 255, -1)
    mask[200:] = 0  # the ground
    if block:
        sky[186:200, 130:210] = 105.0 + rng.normal(0.0, 6.0, (14, 80))
    det = FrameDetector(mask, DetectConfig(structure_cut=structure_cut))
    out = []
    for i in range(frames.stop):
        x0 = int(20 + 1.2 * i)
        img = sky.copy()
        if crown:
            img[174:186, 200:210] = 105.0 + rng.normal(0.0, 8.0, (12, 10))
        obj = np.zeros((H, W), bool)
        obj[180:186, x0:x0 + 40] = True  # its lower edge touches the block's top
        img[obj] = 110.0
        frame = np.clip(img + rng.normal(0, 1.5, img.shape), 0, 255).astype(np.uint8)
        blobs = det.process(frame)
        if i not in frames:
            continue
        ys, xs = np.nonzero(obj)
        u, v = xs.mean(), ys.mean()
        near = min(blobs, key=lambda b: np.hypot(b.u_px - u, b.v_px - v), default=None)
        out.append((u, v, near))
    return out


def _errors(out):
    return np.array([np.hypot(b.u_px - u, b.v_px - v) if b is not None else np.inf
                     for u, v, b in out])


def test_block_joined_to_the_object_drags_its_centroid_without_the_cut():
    out = _run(False)
    err = _errors(out)
    assert np.all(np.isfinite(err))
    assert np.median(err) > 5.0, err
    assert min(b.area_px for _, _, b in out) > 1000  # the object and the block


def test_structure_cut_measures_the_object_alone():
    out = _run(True)
    err = _errors(out)
    assert np.all(np.isfinite(err))
    assert np.max(err) < 0.5, err
    # the blob is the object (240 px), not the object and the block
    areas = np.array([b.area_px for _, _, b in out])
    assert np.all(np.abs(areas - 240) <= 10), areas


def test_structure_cut_leaves_a_free_object_alone():
    a = _run(False, block=False)
    b = _run(True, block=False)
    for (_, _, x), (_, _, y) in zip(a, b):
        assert (x.u_px, x.v_px, x.area_px) == (y.u_px, y.v_px, y.area_px)


def test_structure_cut_is_a_bool_in_the_config():
    assert DetectConfig().structure_cut is True   # the default since 2026-12-13
    assert DetectConfig.from_dict({"structure_cut": False}).structure_cut is False
    with pytest.raises(ConfigError, match="structure_cut"):
        DetectConfig.from_dict({"structure_cut": 1})


def test_structure_cut_drops_the_swaying_crown_of_the_block():
    # the crown is not static (it sways), but the lag references held it: once the block
    # between it and the object is cut, its piece goes too
    frames = range(106, 117)  # the object 6-20 px left of the crown
    err_off = _errors(_run(False, crown=True, frames=frames))
    out = _run(True, crown=True, frames=frames)
    err = _errors(out)
    assert np.all(err_off > 5.0), err_off
    assert np.all(err < 1.0), err
    assert np.median(err) < 0.1, err
    areas = np.array([b.area_px for _, _, b in out])
    assert np.median(areas) == 240, areas


def test_held_pieces_keep_the_moving_part():
    """``_drop_held_pieces`` on hand-made masks: a piece beside the removed structure that
    the references held is dropped, unless it is where the frame changed most, or the
    most changed piece is held too (a slow aircraft that the references held) and it
    changed as densely."""
    keep = np.zeros((20, 40), bool)
    removed = np.zeros_like(keep)
    removed[10:20, 10:30] = True
    keep[2:6, 2:12] = True     # piece 1: the aircraft, over sky in the references
    keep[4:9, 24:30] = True    # piece 2: beside the removed block, held by the references
    held = removed.copy()
    held[4:9, 24:30] = True
    changed = np.zeros_like(keep)
    changed[2:6, 2:12] = True  # the aircraft changed; the crown only in 3 of its 30 px
    changed[4, 24:27] = True
    out = FrameDetector._drop_held_pieces(keep, removed, held, changed)
    assert out[2:6, 2:12].all() and not out[4:9, 24:30].any()
    # the held piece changed as densely as the free one (a crown swaying beside a hovering
    # helicopter): structure stands in front of an aircraft, so it still goes
    changed[4:9, 24:30] = True
    out = FrameDetector._drop_held_pieces(keep, removed, held, changed)
    assert out[2:6, 2:12].all() and not out[4:9, 24:30].any()
    # the most changed piece is held too (a slow aircraft): the dense one stays with it
    held[2:6, 2:12] = True
    out = FrameDetector._drop_held_pieces(keep, removed, held, changed)
    assert (out == keep).all()
    # one piece only: nothing to choose
    one = keep.copy()
    one[2:6, 2:12] = False
    out = FrameDetector._drop_held_pieces(one, removed, held, changed)
    assert (out == one).all()


def _cut(piece: np.ndarray, *, piece_held: bool = False):
    """``FrameDetector._static_cut`` on a 64 x 64 ROI: a static block (rows 48-63, dark in
    the frame and in both lag references, reaching the ROI's bottom border) joined to
    ``piece`` (bool, full resolution), which changed: dark now, sky in the references
    (``piece_held``: dark in the references too, but a different dark: a swaying crown)."""
    det = FrameDetector(np.full((H, W), 255, np.uint8), DetectConfig(structure_cut=True))
    s = det.s
    block = np.zeros((64, 64), bool)
    block[48:] = True
    obj = block | piece
    work = (64 // s, 64 // s)
    cur_w = np.full(work, 150, np.uint8)
    ref = np.full(work, 150, np.uint8)
    cur_w[48 // s:] = ref[48 // s:] = 100
    ys, xs = np.nonzero(piece)
    cur_w[ys // s, xs // s] = 100
    if piece_held:
        ref[ys // s, xs // s] = 125
    d = np.zeros(work, np.uint8)
    d[ys // s, xs // s] = 50
    det._static_refs = (cur_w, ref, ref.copy())
    sky = np.full((64, 64), 150.0, np.float32)
    return obj, det._static_cut(obj, sky, 10.0, 0, 0, 3, d, 10.0)


def test_structure_cut_keeps_a_solid_piece():
    piece = np.zeros((64, 64), bool)
    piece[30:40, 20:32] = True   # 120 px: over 5 % of the 1144 px object
    obj, out = _cut(piece)
    assert np.array_equal(out, piece)


def test_structure_cut_that_leaves_crumbs_measures_nothing():
    # what a jet 80 % hidden behind a tree block leaves after the cut: scattered changed
    # pixels 10-20 px beside its visible part, whose centroid is nobody's
    piece = np.zeros((64, 64), bool)
    piece[40, 4:60:8] = True     # 7 single pixels
    obj, out = _cut(piece)
    assert out.shape == obj.shape and not out.any()


def test_structure_cut_that_leaves_only_what_was_there_before_keeps_the_object():
    # a hovering helicopter is as static as the tree block it hovers by: the cut takes it
    # and leaves the crown's swaying part, which the references held (not sky)
    piece = np.zeros((64, 64), bool)
    piece[30:40, 20:32] = True
    obj, out = _cut(piece, piece_held=True)
    assert np.array_equal(out, obj)
