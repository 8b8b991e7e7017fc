"""``skyfix evaluate classify CROPS_DIR``: the paper's Table 3 on a held-out crop set."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("classify", help="confusion matrix of the crop classifier (Table 3)",
                       description="Classify CROPS_DIR/aircraft and CROPS_DIR/other and print "
                       "the confusion matrix in the paper's Table 3 form (recall, precision, "
                       "total accuracy).")
    p.add_argument("crops_dir", metavar="CROPS_DIR")
    p.add_argument("--model", default=None, help="ONNX model (default: the shipped one)")
    p.add_argument("--threshold", type=float, default=None,
                   help="aircraft probability threshold (default: the model's own)")
    p.add_argument("--json", metavar="FILE", default=None,
                   help="also write the figures as JSON (tp, fn, fp, tn, recall, ...)")
    p.set_defaults(func=run)


def run(args) -> int:
    import json
    from pathlib import Path

    from skyfix.errors import ConfigError
    from skyfix.identify.evaluate import evaluate_crops, format_table3

    if args.threshold is not None and not 0 <= args.threshold <= 1:
        raise ConfigError(None, "--threshold", "a probability in [0, 1]", args.threshold)
    table = evaluate_crops(args.crops_dir, args.model, threshold=args.threshold)
    print(f"model {table['model']}, threshold {table['threshold']:.3f}")
    print(format_table3(table))
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(table, indent=2) + "\n")
    return 0
