"""Table II evaluation (paper Sec. IV-B): matching inside the sROI on an msrs_flow-like folder.

Thin wrapper around :func:`sadnet_sfm.registration.eval_matching.eval_matching`; writes
``OUT/results.json`` and ``OUT/results.md`` and prints the markdown table.

    .venv/bin/python pipelines/eval_matching.py --data ../shared/data/ir_vis/msrs_flow \
        --out outputs/eval_matching [--window-px 48] [--roi boxes|full] [--methods hdm identity]
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sadnet_sfm.registration.eval_matching import METHODS, eval_matching  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Parse arguments, run the evaluation, print OUT/results.md."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True, help="msrs_flow-like folder")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--roi", choices=["boxes", "full"], default="boxes")
    p.add_argument("--window-px", type=float, default=None,
                   help="optional search-window prior (px) for hdm, hdm_plain, dense_sift")
    p.add_argument("--methods", nargs="+", choices=METHODS, default=None)
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
    eval_matching(args.data, args.out, roi=args.roi, window_px=args.window_px,
                  overwrite=args.overwrite, methods=args.methods)
    print((args.out / "results.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
