"""``trainer render CONFIGS.npz --index I --out FILE.png``: one configuration before and after."""

from __future__ import annotations

from pathlib import Path

from protocol import DEFAULT_PROFILE_NAME, profile_names

from .common import CliError, add_parser


def register(sub) -> None:
    p = add_parser(sub, "render", "a configuration before and after simulation, as PNG and GIF")
    p.add_argument("configs", metavar="CONFIGS.npz", help="configurations of one hand topology and one object")
    p.add_argument("--index", type=int, required=True, help="which configuration")
    p.add_argument("--out", required=True, metavar="FILE.png", help="the picture")
    p.add_argument("--gif", default=None, metavar="FILE.gif", help="the animation (default: next to --out)")
    p.add_argument("--profile", default=DEFAULT_PROFILE_NAME, choices=profile_names(), help="simulation profile")
    p.set_defaults(func=run)


def run(args) -> int:
    from protocol import get_profile
    from simworker.configs import ConfigFileError

    from ..pictures.render_sim import render_from_configs

    gif = args.gif or str(Path(args.out).with_suffix(".gif"))
    try:
        sd = render_from_configs(args.configs, args.index, args.out, gif, args.profile)
    except ConfigFileError as exc:
        raise CliError(f"{args.configs}: {exc}") from None
    except (ValueError, KeyError) as exc:
        raise CliError(str(exc)) from None
    stable = sd < get_profile(args.profile).stable_threshold_m
    print(f"wrote {args.out} and {gif}: SD {100 * sd:.2f} cm ({'stable' if stable else 'unstable'})")
    return 0
