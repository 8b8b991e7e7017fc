"""Training the crop classifier (PyTorch, ``train`` extra) and export to one ONNX file.

``train(crops_dir, out_onnx, epochs=..., seed=...)`` reads CROPS_DIR/aircraft/*.png and
CROPS_DIR/other/*.png (the paper's layout), trains the compact CNN from scratch with
augmentation (any rotation, flips, scale, colour gain, noise), picks the aircraft threshold on a
held-out validation split or a separate validation folder (``val_dir``; highest recall at
precision >= ``target_precision``), and exports a single self-contained ONNX file whose
metadata carries classes, input size and threshold. :func:`synthetic_crop_sets` renders the
default model's training and validation crops from the simulator, in parallel processes.

Only this module imports torch, and only inside its functions.
"""

from __future__ import annotations

import json
import logging
import os
import time
import warnings
from pathlib import Path

import numpy as np

from skyfix.errors import ConfigError, DataError

log = logging.getLogger(__name__)

__all__ = ["train", "synthetic_crops", "synthetic_crop_sets", "load_crop_dir", "build_model",
           "export_onnx", "IMAGE_SUFFIXES"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
CLASSES = ("other", "aircraft")


def load_crop_dir(crops_dir: str | Path, size: int = 32) -> tuple[np.ndarray, np.ndarray, list]:
    """Load CROPS_DIR/aircraft and CROPS_DIR/other as preprocessed arrays.

    Returns x float32 (N, 3, S, S), y int64 (N,) (1 = aircraft), file paths.
    """
    import cv2

    from skyfix.identify.classify import preprocess_crops

    root = Path(crops_dir)
    if not root.is_dir():
        raise ConfigError(None, "CROPS_DIR", "a folder with aircraft/ and other/ subfolders",
                          str(root))
    files, labels = [], []
    for label, cls in enumerate(CLASSES):
        d = root / cls
        if not d.is_dir():
            raise DataError(root, f"has no '{cls}/' subfolder (expected {root}/aircraft/*.png "
                            f"and {root}/other/*.png)")
        fs = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not fs:
            raise DataError(d, f"has no images (expected *.png crops of class '{cls}')")
        files += fs
        labels += [label] * len(fs)
    imgs = []
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            raise DataError(f, "not a readable image")
        imgs.append(img)
    x, _ = preprocess_crops(imgs, size)
    return x, np.asarray(labels, np.int64), files


def build_model(width: int = 16):
    """The compact CNN (torch.nn.Module): 4 conv stages, global pooling, linear head.

    Input (N, 3, S, S) in [0, 1]; each crop is standardized inside the network; output
    softmax probabilities (N, 2) [other, aircraft]. About 63 k parameters at width 16.
    """
    import torch
    from torch import nn

    def block(cin, cout):
        return [nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout),
                nn.ReLU(inplace=True)]

    class CropNet(nn.Module):
        def __init__(self, c: int):
            super().__init__()
            self.features = nn.Sequential(
                *block(3, c), *block(c, c), nn.MaxPool2d(2),
                *block(c, 2 * c), nn.MaxPool2d(2),
                *block(2 * c, 4 * c), nn.MaxPool2d(2),
                *block(4 * c, 4 * c),
            )
            self.head = nn.Sequential(nn.Flatten(), nn.Dropout(0.2), nn.Linear(8 * c, 2))

        def logits(self, x):
            m = x.mean(dim=(1, 2, 3), keepdim=True)
            s = x.std(dim=(1, 2, 3), keepdim=True)
            x = (x - m) / (s + 0.02)
            f = self.features(x)
            f = torch.cat([f.mean(dim=(2, 3)), f.amax(dim=(2, 3))], dim=1)
            return self.head(f)

        def forward(self, x):
            return torch.softmax(self.logits(x), dim=1)

    return CropNet(width)


def _augment(xb, gen):
    """Random rotation (any angle), flip, scale, shift, per-channel gain, blur-free noise."""
    import torch
    import torch.nn.functional as F

    n = xb.shape[0]
    ang = torch.rand(n, generator=gen) * 2 * np.pi
    scale = torch.exp((torch.rand(n, generator=gen) - 0.5) * 0.5)  # 0.78-1.28
    flip = torch.where(torch.rand(n, generator=gen) < 0.5, -1.0, 1.0)
    cos, sin = torch.cos(ang) / scale, torch.sin(ang) / scale
    theta = torch.zeros(n, 2, 3)
    theta[:, 0, 0] = cos * flip
    theta[:, 0, 1] = -sin
    theta[:, 1, 0] = sin * flip
    theta[:, 1, 1] = cos
    theta[:, :, 2] = (torch.rand(n, 2, generator=gen) - 0.5) * 0.2
    grid = F.affine_grid(theta, list(xb.shape), align_corners=False)
    xb = F.grid_sample(xb, grid, mode="bilinear", padding_mode="border", align_corners=False)
    gain = 1 + (torch.rand(n, 3, 1, 1, generator=gen) - 0.5) * 0.3
    bright = (torch.rand(n, 1, 1, 1, generator=gen) - 0.5) * 0.3
    contrast = torch.exp((torch.rand(n, 1, 1, 1, generator=gen) - 0.5) * 0.8)
    m = xb.mean(dim=(1, 2, 3), keepdim=True)
    xb = (xb - m) * contrast + m + bright
    xb = xb * gain + torch.randn(xb.shape, generator=gen) * (torch.rand(n, 1, 1, 1, generator=gen) * 0.03)
    return xb.clamp(0, 1)


def _pick_threshold(p: np.ndarray, y: np.ndarray, target_precision: float) -> float:
    """Threshold on (p, y) with the highest recall at precision >= target_precision.

    0.5 when no threshold reaches the target (the report then says so) or when 0.5 already
    does (it is never lowered below 0.5: a small validation set cannot justify it).
    """
    order = np.argsort(-p, kind="stable")
    ps, ys = p[order], y[order]
    tp = np.cumsum(ys == 1)
    fp = np.cumsum(ys == 0)
    prec = tp / np.maximum(tp + fp, 1)
    # only cut between distinct scores
    last_of_value = np.r_[ps[1:] != ps[:-1], True]
    ok = np.nonzero((prec >= target_precision) & last_of_value)[0]
    if len(ok) == 0:
        return 0.5
    k = ok[-1]
    nxt = ps[k + 1] if k + 1 < len(ps) else 0.0
    return float(max(0.5, 0.5 * (ps[k] + nxt)))


def export_onnx(model, out_onnx: str | Path, size: int, metadata: dict) -> Path:
    """Export to ONE self-contained ONNX file (weights inside, no side file) with metadata."""
    import onnx
    import torch

    out = Path(out_onnx)
    out.parent.mkdir(parents=True, exist_ok=True)
    model.eval()
    dummy = torch.zeros(2, 3, size, size)
    tmp = out.with_name(out.name + ".tmp")
    with warnings.catch_warnings():  # the TorchScript exporter is deprecated but single-file
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(model, (dummy,), str(tmp), input_names=["crop"],
                          output_names=["prob"], dynamic_axes={"crop": {0: "n"}, "prob": {0: "n"}},
                          opset_version=17, dynamo=False)
    m = onnx.load(str(tmp))
    for k, v in metadata.items():
        entry = m.metadata_props.add()
        entry.key, entry.value = str(k), str(v)
    onnx.checker.check_model(m)
    onnx.save(m, str(tmp), save_as_external_data=False)
    tmp.replace(out)
    return out


def _check_options(epochs, batch_size, size, width, lr, val_fraction, target_precision,
                   threads, max_steps) -> None:
    """ConfigError naming the option for nonsense numeric training options."""
    def is_int(v):
        return isinstance(v, (int, np.integer)) and not isinstance(v, bool)

    for key, v in (("epochs", epochs), ("batch_size", batch_size), ("width", width)):
        if not is_int(v) or v < 1:
            raise ConfigError(None, key, "a positive integer", v)
    if not is_int(size) or size < 8:
        raise ConfigError(None, "size", "an integer >= 8 (input side in pixels)", size)
    if threads is not None and (not is_int(threads) or threads < 1):
        raise ConfigError(None, "threads", "a positive integer", threads)
    if max_steps is not None and (not is_int(max_steps) or max_steps < 1):
        raise ConfigError(None, "max_steps", "a positive integer", max_steps)
    if not (isinstance(lr, (int, float)) and np.isfinite(lr) and lr > 0):
        raise ConfigError(None, "lr", "a positive learning rate", lr)
    if not (isinstance(val_fraction, (int, float)) and 0 <= val_fraction < 1):
        raise ConfigError(None, "val_fraction", "a fraction in [0, 1)", val_fraction)
    if not (isinstance(target_precision, (int, float)) and 0 < target_precision <= 1):
        raise ConfigError(None, "target_precision", "a precision in (0, 1]", target_precision)


def train(crops_dir: str | Path, out_onnx: str | Path, *, epochs: int = 30, seed: int = 0,
          batch_size: int = 128, size: int = 32, width: int = 16, lr: float = 3e-3,
          val_fraction: float = 0.1, target_precision: float = 0.995,
          threads: int | None = None, max_steps: int | None = None,
          progress: bool = True, trained_on: str = "",
          val_dir: str | Path | None = None) -> dict:
    """Train the crop classifier from CROPS_DIR and write a single-file ONNX model.

    Parameters
    ----------
    crops_dir : folder with ``aircraft/`` and ``other/`` image subfolders
    out_onnx : output .onnx path
    epochs : passes over the training split
    seed : seeds the split, initialization, batches and augmentation
    max_steps : stop after this many optimizer steps (quick tests)
    threads : torch CPU threads (default: all cores, at most 8)
    val_dir : a separate validation CROPS_DIR for the threshold (then every crop of
        crops_dir trains and ``val_fraction`` is not used); it is read after training

    Returns
    -------
    dict: n_train, n_val, val accuracy / recall / precision at the chosen threshold,
    threshold, train_time_s, out_onnx.
    """
    import torch
    import torch.nn.functional as F

    _check_options(epochs, batch_size, size, width, lr, val_fraction, target_precision,
                   threads, max_steps)
    t0 = time.perf_counter()
    torch.manual_seed(seed)
    torch.set_num_threads(threads or min(8, os.cpu_count() or 1))
    x, y, _ = load_crop_dir(crops_dir, size)
    rng = np.random.default_rng(seed)
    idx = rng.permutation(len(y))
    if val_dir is None:
        n_val = int(round(len(y) * val_fraction)) if len(y) >= 20 else 0
    else:
        n_val = 0
    val, tr = idx[:n_val], idx[n_val:]
    xt, yt = torch.from_numpy(x[tr]), torch.from_numpy(y[tr])
    model = build_model(width)
    steps_per_epoch = max(1, int(np.ceil(len(tr) / batch_size)))
    total = epochs * steps_per_epoch if max_steps is None else min(max_steps, epochs * steps_per_epoch)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=max(total, 1),
                                                pct_start=0.15)
    # class balance: weight classes inversely to their counts
    counts = np.bincount(y[tr], minlength=2).astype(float)
    w = torch.tensor(counts.sum() / (2 * np.maximum(counts, 1)), dtype=torch.float32)
    gen = torch.Generator().manual_seed(seed)
    step = 0
    model.train()
    for ep in range(epochs):
        perm = torch.randperm(len(tr), generator=gen)
        run_loss = 0.0
        for b in range(steps_per_epoch):
            if step >= total:
                break
            j = perm[b * batch_size:(b + 1) * batch_size]
            xb = _augment(xt[j], gen)
            loss = F.cross_entropy(model.logits(xb), yt[j], weight=w, label_smoothing=0.02)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            run_loss += float(loss.detach())
        if progress:
            log.warning("epoch %d/%d loss %.4f (%.0f s)", ep + 1, epochs,
                        run_loss / steps_per_epoch, time.perf_counter() - t0)
        if step >= total:
            break
    model.eval()
    t_train = time.perf_counter() - t0
    if val_dir is not None:
        xv, yv, _ = load_crop_dir(val_dir, size)
    else:
        xv, yv = x[val], y[val]
    n_val = len(yv)
    report = {"n_train": int(len(tr)), "n_val": int(n_val), "epochs": epochs, "steps": step,
              "seed": seed, "size": size, "width": width, "batch_size": batch_size, "lr": lr,
              "val_source": str(Path(val_dir).name) if val_dir is not None else "split"}
    threshold = 0.5
    if n_val:
        with torch.no_grad():
            pv = np.concatenate([model(torch.from_numpy(xv[i:i + 1024]))[:, 1].numpy()
                                 for i in range(0, n_val, 1024)])
        threshold = _pick_threshold(pv, yv, target_precision)
        pred = pv >= threshold
        tp = int(np.sum(pred & (yv == 1)))
        fp = int(np.sum(pred & (yv == 0)))
        fn = int(np.sum(~pred & (yv == 1)))
        report.update(val_accuracy=float(np.mean(pred == (yv == 1))),
                      val_recall=tp / max(tp + fn, 1), val_precision=tp / max(tp + fp, 1))
    report["threshold"] = threshold
    report["train_time_s"] = round(t_train, 1)
    report["total_time_s"] = round(time.perf_counter() - t0, 1)
    report["threads"] = torch.get_num_threads()
    meta = {"skyfix:classes": ",".join(CLASSES), "skyfix:input_size": size,
            "skyfix:threshold": f"{threshold:.6g}", "skyfix:input": "BGR float [0,1] NCHW",
            "skyfix:trained_on": trained_on or str(Path(crops_dir).name),
            "skyfix:train_report": json.dumps(report)}
    export_onnx(model, out_onnx, size, meta)
    report["out_onnx"] = str(out_onnx)
    return report


def synthetic_crops(out_dir: str | Path, n_per_class: int, seed: int = 0) -> str:
    """Write training crops for the default model; returns a description of their source.

    Uses the simulator's exporter (:func:`skyfix.simulate.export_crops`) when it is
    available, else identify's own renderer (:mod:`skyfix.identify.synthetic`), with a
    warning.
    """
    try:
        from skyfix.simulate import export_crops

        export_crops(out_dir, n_per_class=n_per_class, seed=seed)
        return f"skyfix.simulate.export_crops(n_per_class={n_per_class}, seed={seed})"
    except (ImportError, NotImplementedError) as exc:
        log.warning("simulator crops unavailable (%s); using skyfix.identify.synthetic", exc)
    from skyfix.identify.synthetic import make_crop_set

    make_crop_set(out_dir, n_per_class, seed)
    return f"skyfix.identify.synthetic.make_crop_set(n_per_class={n_per_class}, seed={seed})"


def _render_job(job):
    out_dir, n, seed = job
    t0 = time.perf_counter()
    source = synthetic_crops(out_dir, n, seed)
    return source, time.perf_counter() - t0


def synthetic_crop_sets(out_dir: str | Path, n_per_class: int = 3000,
                        n_val_per_class: int = 1500, seed: int = 0,
                        workers: int = 2) -> dict:
    """Render the default model's training and validation crops, in parallel processes.

    Training crops: ``export_crops(n_per_class, seed)`` into ``out_dir/train``; validation
    crops (for the threshold only): ``export_crops(n_val_per_class, seed + 1)`` into
    ``out_dir/val`` (other scenes: the simulator seeds each scene with ``seed * 100003 +
    scene``). Same arguments, same crops.

    Returns dict: train_dir, val_dir, source (for ``skyfix:trained_on``), render_s (wall),
    render_s_per_set.
    """
    from concurrent.futures import ProcessPoolExecutor

    for key, v in (("n_per_class", n_per_class), ("n_val_per_class", n_val_per_class),
                   ("workers", workers)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
            raise ConfigError(None, key, "a positive integer", v)
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(None, "seed", "a non-negative integer", seed)
    out = Path(out_dir)
    jobs = [(str(out / "train"), int(n_per_class), int(seed)),
            (str(out / "val"), int(n_val_per_class), int(seed) + 1)]
    t0 = time.perf_counter()
    if workers > 1:
        import multiprocessing as mp

        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)),
                                 mp_context=mp.get_context("spawn")) as ex:
            results = list(ex.map(_render_job, jobs))
    else:
        results = [_render_job(j) for j in jobs]
    return {"train_dir": out / "train", "val_dir": out / "val",
            "source": f"{results[0][0]}; validation {results[1][0]}",
            "render_s": time.perf_counter() - t0,
            "render_s_per_set": [round(r[1], 1) for r in results]}
