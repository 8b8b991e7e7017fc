"""An aircraft passing a static block joined to it: ``DetectConfig.structure_cut``."""

import cv2
import numpy as np
import pytest

from skyfix.detect.config import DetectConfig
from skyfix.detect.core import FrameDetector
from skyfix.errors import ConfigError

W = H = 320


def _run(structure_cut: bool, *, block: bool = True):
    """A 40 x 6 px dark object (-40 grey on a 150 sky) flying right 1.2 px/frame along the
    top of a dark textured block (a roof or a tree block, 80 x 14 px, -45 grey) that stands
    on the masked ground; mode "lag" with its defaults (30 / 90 frames). Returns per frame
    over the block (truth centroid u, v; the nearest blob or None)."""
    rng = np.random.default_rng(3)
    sky = np.full((H, W), 150.0)
    mask = np.zeros((H, W), np.uint8)
    cv2.circle(mask, (W // 2, H // 2), 155, 255, -1)
    mask[200:] = 0  # the ground
    if block:
        sky[186:200, 130:210] = 105.0 + rng.normal(0.0, 6.0, (14, 80))
    det = FrameDetector(mask, DetectConfig(structure_cut=structure_cut))
    out = []
    for i in range(130):
        x0 = int(20 + 1.2 * i)
        img = sky.copy()
        obj = np.zeros((H, W), bool)
        obj[180:186, x0:x0 + 40] = True  # its lower edge touches the block's top
        img[obj] = 110.0
        frame = np.clip(img + rng.normal(0, 1.5, img.shape), 0, 255).astype(np.uint8)
        blobs = det.process(frame)
        if i < 100:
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
    assert DetectConfig().structure_cut is False
    assert DetectConfig.from_dict({"structure_cut": True}).structure_cut is True
    with pytest.raises(ConfigError, match="structure_cut"):
        DetectConfig.from_dict({"structure_cut": 1})
