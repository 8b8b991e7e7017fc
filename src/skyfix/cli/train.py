"""``skyfix train``: train the aircraft / other crop classifier (needs the ``train`` extra)."""

from __future__ import annotations

import argparse

DESCRIPTION = """Train the compact CNN on bounding-box crops and export one ONNX file.

CROPS_DIR holds aircraft/*.png and other/*.png (the paper's layout: annotate crops of your own
cameras by sorting them into the two folders). --synthetic trains on simulator crops instead
(skyfix.simulate.export_crops: training crops with --seed, validation crops for the threshold
with --seed + 1, rendered in parallel), reproducing the shipped default model.
"""

# the shipped default model's recipe (skyfix train --synthetic)
SYNTHETIC_EPOCHS = 24
SYNTHETIC_N_PER_CLASS = 3000
SYNTHETIC_N_VAL_PER_CLASS = 1500


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _non_negative_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") \
            from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {v}")
    return v


def register(sub) -> None:
    p = sub.add_parser("train", help="train the crop classifier (aircraft / other)",
                       description=DESCRIPTION)
    p.add_argument("crops_dir", nargs="?", metavar="CROPS_DIR",
                   help="folder with aircraft/ and other/ crop images")
    p.add_argument("--synthetic", action="store_true",
                   help="train on simulator crops (the shipped default model's recipe)")
    p.add_argument("-o", "--output", required=True, metavar="MODEL.onnx", help="output model")
    p.add_argument("--epochs", type=_positive_int, default=None,
                   help=f"passes over the training set (default 30; --synthetic: "
                   f"{SYNTHETIC_EPOCHS})")
    p.add_argument("--seed", type=_non_negative_int, default=0)
    p.add_argument("--n-per-class", type=_positive_int, default=SYNTHETIC_N_PER_CLASS,
                   help=f"--synthetic: training crops per class to generate (default "
                   f"{SYNTHETIC_N_PER_CLASS})")
    p.add_argument("--n-val-per-class", type=_positive_int, default=SYNTHETIC_N_VAL_PER_CLASS,
                   help=f"--synthetic: validation crops per class (threshold only; default "
                   f"{SYNTHETIC_N_VAL_PER_CLASS})")
    p.add_argument("--val-dir", metavar="DIR", default=None,
                   help="CROPS_DIR only: a separate validation crop folder for the threshold "
                   "(default: 10 %% of CROPS_DIR)")
    p.add_argument("--threads", type=_positive_int, default=None,
                   help="torch CPU threads (default: all cores, at most 8; --synthetic: 1)")
    p.add_argument("--workers", type=_positive_int, default=2,
                   help="--synthetic: processes rendering crops in parallel (default 2)")
    p.add_argument("--keep-crops", metavar="DIR", default=None,
                   help="--synthetic: write the generated crops here (DIR/train, DIR/val; "
                   "else a temporary folder)")
    p.set_defaults(func=run)


def run(args) -> int:
    import logging
    import tempfile
    import time
    from pathlib import Path

    from skyfix.errors import ConfigError

    if bool(args.crops_dir) == bool(args.synthetic):
        raise ConfigError(None, "CROPS_DIR", "either a CROPS_DIR or --synthetic (not both)")
    if args.synthetic and args.val_dir:
        raise ConfigError(None, "--val-dir", "only with CROPS_DIR (--synthetic renders its own)")
    try:
        import torch  # noqa: F401
    except ImportError:
        raise ConfigError(None, "train", "PyTorch installed (pip install 'skyfix[train]')") \
            from None
    from skyfix.identify.train import synthetic_crop_sets, train

    logging.getLogger("skyfix.identify.train").setLevel(logging.INFO)
    epochs = args.epochs
    t0 = time.perf_counter()
    render_s = None
    with tempfile.TemporaryDirectory(prefix="skyfix-crops-") as tmp:
        if args.synthetic:
            crops = Path(args.keep_crops) if args.keep_crops else Path(tmp)
            sets = synthetic_crop_sets(crops, args.n_per_class, args.n_val_per_class,
                                       args.seed, workers=args.workers)
            render_s = sets["render_s"]
            print(f"rendered simulator crops in {render_s:.0f} s ({args.workers} workers)",
                  flush=True)
            crops, val_dir, source = sets["train_dir"], sets["val_dir"], sets["source"]
            epochs = epochs or SYNTHETIC_EPOCHS
            # one thread: the recipe's (bit-for-bit reproducible; two threads on two shared
            # cores were slower, the crop rendering already uses the cores in parallel)
            threads = args.threads or 1
        else:
            crops, source = Path(args.crops_dir), Path(args.crops_dir).name
            val_dir = Path(args.val_dir) if args.val_dir else None
            epochs = epochs or 30
            threads = args.threads
        report = train(crops, args.output, epochs=epochs, seed=args.seed, threads=threads,
                       trained_on=source, val_dir=val_dir)
    print(f"wrote {report['out_onnx']}: {report['n_train']} training and {report['n_val']} "
          f"validation crops, {report['steps']} steps, training {report['train_time_s']:.0f} s"
          + (f", rendering {render_s:.0f} s" if render_s is not None else "")
          + f", {time.perf_counter() - t0:.0f} s in all")
    if report.get("n_val"):
        print(f"validation at threshold {report['threshold']:.3f}: accuracy "
              f"{100 * report['val_accuracy']:.1f} %, aircraft recall "
              f"{100 * report['val_recall']:.1f} %, precision {100 * report['val_precision']:.1f} %")
    return 0
