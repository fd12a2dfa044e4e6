"""``trainer show``: the hand model and/or objects, rendered to a PNG."""

from __future__ import annotations

from .common import CliError, add_parser


def register(sub) -> None:
    p = add_parser(sub, "show", "render the hand model and/or objects to a PNG")
    p.add_argument("--hand", action="store_true", help="show the hand (the procedural hand, or MANO with --mano)")
    p.add_argument("--mano", metavar="DIR", help="folder with MANO_RIGHT.pkl")
    p.add_argument("--pose", default="rest", choices=("rest", "random", "fist"), help="the hand's pose")
    p.add_argument("--object", action="append", metavar="NAME", help="YCB name or id, or 'all'; repeatable")
    p.add_argument("--out", required=True, metavar="FILE.png", help="the picture")
    p.add_argument("--width", type=int, default=640, help="picture width (px)")
    p.add_argument("--height", type=int, default=480, help="picture height (px)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random pose")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..objects import list_objects
    from ..pictures.show import show

    objects = []
    for name in args.object or []:
        objects += list_objects() if name == "all" else [name]
    try:
        show("procedural" if args.hand and not args.mano else ("mano" if args.hand else None), args.pose, objects,
             args.out, args.width, args.height, args.seed, args.mano)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        raise CliError(str(exc).strip("'\"")) from None
    print(f"wrote {args.out}")
    return 0
