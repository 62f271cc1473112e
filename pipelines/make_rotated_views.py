"""Write lego / fox (or any image set with a reference) with a third of the views rotated.

Every third view (from the second) is rotated by 90, 180, 270 deg and an arbitrary angle in
turn; images, masks and the reference cameras are transformed together
(:mod:`datasets.rotated`). Then::

    python pipelines/make_rotated_views.py --dataset lego --out outputs/lego_rot
    sadnet-sfm reconstruct outputs/lego_rot/images --masks outputs/lego_rot/masks --out R
    sadnet-sfm evaluate R --reference outputs/lego_rot/reference.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv: list[str] | None = None) -> Path:
    from datasets.multiview import LEGO_BACKGROUND, prepare_fox, prepare_lego
    from datasets.rotated import rotate_set

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawTextHelpFormatter)
    parser.add_argument("--dataset", choices=["fox", "lego"], default=None)
    parser.add_argument("--data-root", type=Path, default=REPO.parent / "shared" / "data")
    parser.add_argument("--images", type=Path, default=None)
    parser.add_argument("--masks", type=Path, default=None)
    parser.add_argument("--reference", type=Path, default=None)
    parser.add_argument("--out", type=Path, required=True, help="output folder (not shared/)")
    parser.add_argument("--every", type=int, default=3, help="rotate one view in this many")
    parser.add_argument("--seed", type=int, default=0, help="seed of the arbitrary angles")
    args = parser.parse_args(argv)
    fill = 0
    if args.dataset is not None:
        root = args.data_root / "multiview" / args.dataset
        if not root.is_dir():
            raise SystemExit(f"{root} not found: --dataset needs ../shared/data")
        if args.dataset == "lego":
            prepared = prepare_lego(root, args.out / "upright")
            fill = LEGO_BACKGROUND
        else:
            prepared = prepare_fox(root, args.out / "upright")
        args.images, args.masks = prepared.images_dir, prepared.masks_dir
        args.reference = prepared.reference
    if args.images is None or args.masks is None or args.reference is None:
        raise SystemExit("give --dataset, or --images, --masks and --reference")
    angles = rotate_set(args.images, args.masks, args.reference, args.out, args.every,
                        args.seed, fill)
    print(f"rotated {len(angles)} views into {args.out}: "
          + ", ".join(f"{n} {a:g}" for n, a in angles.items()))
    return args.out


if __name__ == "__main__":
    main()
