"""``skyfix train``: train the aircraft / other crop classifier (needs the ``train`` extra)."""

from __future__ import annotations

DESCRIPTION = """Train the compact CNN on bounding-box crops and export one ONNX file.

CROPS_DIR holds aircraft/*.png and other/*.png (the paper's layout: annotate crops of your own
cameras by sorting them into the two folders). --synthetic trains on simulator crops instead
(skyfix.simulate.export_crops), reproducing the shipped default model.
"""


def register(sub) -> None:
    p = sub.add_parser("train", help="train the crop classifier (aircraft / other)",
                       description=DESCRIPTION)
    p.add_argument("crops_dir", nargs="?", metavar="CROPS_DIR",
                   help="folder with aircraft/ and other/ crop images")
    p.add_argument("--synthetic", action="store_true",
                   help="train on simulator crops (the shipped default model's recipe)")
    p.add_argument("-o", "--output", required=True, metavar="MODEL.onnx", help="output model")
    p.add_argument("--epochs", type=int, default=None,
                   help="passes over the training set (default 30; --synthetic: 24)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-per-class", type=int, default=3000,
                   help="--synthetic: crops per class to generate (default 3000)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--keep-crops", metavar="DIR", default=None,
                   help="--synthetic: write the generated crops here (else a temporary folder)")
    p.set_defaults(func=run)


def run(args) -> int:
    import logging
    import tempfile
    from pathlib import Path

    from skyfix.errors import ConfigError

    if bool(args.crops_dir) == bool(args.synthetic):
        raise ConfigError(None, "CROPS_DIR", "either a CROPS_DIR or --synthetic (not both)")
    try:
        import torch  # noqa: F401
    except ImportError:
        raise ConfigError(None, "train", "PyTorch installed (pip install 'skyfix[train]')") \
            from None
    from skyfix.identify.train import synthetic_crops, train

    logging.getLogger("skyfix.identify.train").setLevel(logging.INFO)
    epochs = args.epochs
    with tempfile.TemporaryDirectory(prefix="skyfix-crops-") as tmp:
        if args.synthetic:
            crops = Path(args.keep_crops) if args.keep_crops else Path(tmp)
            source = synthetic_crops(crops, args.n_per_class, args.seed)
            epochs = epochs or 24
        else:
            crops, source = Path(args.crops_dir), Path(args.crops_dir).name
            epochs = epochs or 30
        report = train(crops, args.output, epochs=epochs, seed=args.seed, threads=args.threads,
                       trained_on=source)
    print(f"wrote {report['out_onnx']}: {report['n_train']} training and {report['n_val']} "
          f"validation crops, {report['steps']} steps, {report['train_time_s']:.0f} s")
    if report.get("n_val"):
        print(f"validation at threshold {report['threshold']:.3f}: accuracy "
              f"{100 * report['val_accuracy']:.1f} %, aircraft recall "
              f"{100 * report['val_recall']:.1f} %, precision {100 * report['val_precision']:.1f} %")
    return 0
