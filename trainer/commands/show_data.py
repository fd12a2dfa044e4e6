"""``trainer show-data DIR --out FILE.png``: a contact sheet of synthetic samples."""

from __future__ import annotations

from .common import CliError, add_parser


def register(sub) -> None:
    p = add_parser(sub, "show-data", "contact sheet of samples with projected joints and object corners")
    p.add_argument("data", metavar="DIR", help="a synthetic data set's folder")
    p.add_argument("--out", required=True, metavar="FILE.png", help="the picture")
    p.add_argument("--split", default="train", help="which split")
    p.add_argument("--num", type=int, default=16, help="number of samples")
    p.add_argument("--columns", type=int, default=4, help="samples per row")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..data.sheet import contact_sheet
    from ..data.synth import SyntheticDataset

    try:
        ds = SyntheticDataset(args.data, args.split)
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None
    contact_sheet([ds[i] for i in range(min(args.num, len(ds)))], args.out, columns=args.columns)
    print(f"wrote {args.out}")
    return 0
