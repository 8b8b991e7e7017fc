"""Crop classifier aircraft / other: ONNX Runtime inference of the compact CNN.

The network (trained by :mod:`skyfix.identify.train`) takes ``crop``: float32 (N, 3, S, S),
BGR channel order, values in [0, 1] (S = 32 for the default model); it standardizes each crop
itself (mean and standard deviation over the crop) and returns ``prob``: (N, 2) softmax
probabilities, columns in the order of the model's ``skyfix:classes`` metadata
(``other,aircraft``). Preprocessing here (:func:`preprocess_crops`): decode PNG, pad to a
square by replicating the border, resize to S x S (area interpolation when shrinking).

PyTorch is never imported here; only ONNX Runtime.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np

from skyfix.errors import DataError

log = logging.getLogger(__name__)

__all__ = ["Classifier", "preprocess_crops", "decode_crop", "default_model_path"]

DEFAULT_INPUT_SIZE = 32


def default_model_path() -> Path:
    """The shipped default model, ``skyfix/identify/models/default.onnx``."""
    return Path(__file__).with_name("models") / "default.onnx"


def decode_crop(crop) -> np.ndarray | None:
    """A BGR uint8 (h, w, 3) array from PNG bytes or an array; None if empty or unreadable."""
    if crop is None:
        return None
    if isinstance(crop, (bytes, bytearray, memoryview)):
        if len(crop) == 0:
            return None
        img = cv2.imdecode(np.frombuffer(crop, np.uint8), cv2.IMREAD_COLOR)
    else:
        img = np.asarray(crop)
        if img.ndim == 2:
            img = cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_GRAY2BGR)
    if img is None or img.ndim != 3 or img.shape[0] == 0 or img.shape[1] == 0:
        return None
    return img


def _square(img: np.ndarray, size: int) -> np.ndarray:
    h, w = img.shape[:2]
    if h != w:
        d = abs(h - w)
        a, b = d // 2, d - d // 2
        img = cv2.copyMakeBorder(img, a if h < w else 0, b if h < w else 0,
                                 a if w < h else 0, b if w < h else 0, cv2.BORDER_REPLICATE)
    s = img.shape[0]
    if s == size:
        return img
    interp = cv2.INTER_AREA if s > size else cv2.INTER_LINEAR
    return cv2.resize(img, (size, size), interpolation=interp)


def _decode_square(crops: Sequence, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Crops to uint8 (N, size, size, 3) BGR squares and a valid mask (see preprocess_crops)."""
    x = np.zeros((len(crops), size, size, 3), np.uint8)
    valid = np.zeros(len(crops), bool)
    for i, c in enumerate(crops):
        img = decode_crop(c)
        if img is None:
            continue
        x[i] = _square(img[..., :3], size)
        valid[i] = True
    return x, valid


def _to_input(x_u8: np.ndarray) -> np.ndarray:
    """uint8 (N, S, S, 3) squares to the network input float32 (N, 3, S, S) in [0, 1]."""
    return np.ascontiguousarray(x_u8.transpose(0, 3, 1, 2), np.float32) * np.float32(1 / 255)


def preprocess_crops(crops: Iterable, size: int = DEFAULT_INPUT_SIZE
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Crops (PNG bytes or BGR arrays) to the network input.

    Returns
    -------
    x : float32 (N, 3, size, size), BGR, [0, 1]
    valid : bool (N,), False where a crop was empty or not decodable (its x is zeros)
    """
    x, valid = _decode_square(list(crops), size)
    return _to_input(x), valid


class Classifier:
    """Aircraft / other classifier on bounding-box crops (ONNX Runtime, CPU).

    Parameters
    ----------
    model_path : an .onnx file from ``skyfix train``; the shipped default model if None
    threads : ONNX Runtime intra-op threads (1 = one core)
    batch_size : crops per inference call

    Attributes
    ----------
    threshold : aircraft-probability threshold chosen at training time on the validation set
        (``skyfix:threshold`` metadata; 0.5 if absent)
    input_size : S of the (N, 3, S, S) input
    """

    def __init__(self, model_path: str | Path | None = None, *, threads: int = 1,
                 batch_size: int = 512):
        import onnxruntime as ort

        path = Path(model_path) if model_path is not None else default_model_path()
        if not path.is_file():
            raise DataError(path, "model file not found (expected an .onnx file from "
                            "'skyfix train')")
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types
            raise DataError(path, f"not a loadable ONNX model: {exc}") from None
        self.path = path
        self.batch_size = int(batch_size)
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        meta = self.session.get_modelmeta().custom_metadata_map
        shape = inp.shape
        if len(shape) != 4 or shape[1] != 3:
            raise DataError(path, f"expected a model input of shape (N, 3, S, S), got {shape}")
        self.input_size = int(meta.get("skyfix:input_size", shape[2]))
        self.classes = meta.get("skyfix:classes", "other,aircraft").split(",")
        if "aircraft" not in self.classes or len(self.classes) != 2:
            raise DataError(path, f"expected classes 'other,aircraft', got {self.classes}")
        self._aircraft_col = self.classes.index("aircraft")
        self.threshold = float(meta.get("skyfix:threshold", 0.5))
        self.metadata = dict(meta)

    def predict_proba_array(self, x: np.ndarray) -> np.ndarray:
        """Aircraft probability (N,) of preprocessed input (N, 3, S, S) float32."""
        x = np.asarray(x, np.float32)
        out = np.empty(len(x), np.float32)
        for i in range(0, len(x), self.batch_size):
            p = self.session.run(None, {self.input_name: x[i:i + self.batch_size]})[0]
            out[i:i + self.batch_size] = p[:, self._aircraft_col]
        return out

    def predict_proba(self, crops: Sequence) -> np.ndarray:
        """Aircraft probability (N,) of crops (PNG bytes or BGR arrays); NaN where unreadable."""
        # the valid crops go to the network in batches of batch_size, as
        # predict_proba_array(preprocess_crops(crops)[0][valid]) would send them, but the
        # float input is made one batch at a time (not 12 KiB per crop for all at once)
        x_u8, valid = _decode_square(list(crops), self.input_size)
        p = np.full(len(x_u8), np.nan, np.float32)
        rows = np.nonzero(valid)[0]
        for i in range(0, len(rows), self.batch_size):
            r = rows[i:i + self.batch_size]
            out = self.session.run(None, {self.input_name: _to_input(x_u8[r])})[0]
            p[r] = out[:, self._aircraft_col]
        return p

    def predict(self, crops: Sequence, threshold: float | None = None) -> np.ndarray:
        """True where a crop is classified aircraft (probability >= threshold)."""
        p = self.predict_proba(crops)
        return np.nan_to_num(p, nan=0.0) >= (self.threshold if threshold is None else threshold)
