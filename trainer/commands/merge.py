"""``trainer merge REFINED.npz SHARD.npz...``: the outputs of ``trainer refine --shard I/N`` put back together,
as one client would have written them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .common import CliError, add_parser, say

SUMMED = ("n", "gained", "lost", "kept_input", "unrepaired")  # counts; every other number of a summary is a mean


def register(sub) -> None:
    p = add_parser(sub, "merge", "put the shards of trainer refine --shard I/N back together",
                   "Reads the N outputs of `trainer refine --shard I/N` (with the .json summary beside each) and "
                   "writes one REFINED.npz (rows in the input's order), its .csv report and its .json summary "
                   "(counts summed, means weighted by the shards' rows), as one client would have written them.")
    p.add_argument("out", metavar="REFINED.npz", help="the merged output")
    p.add_argument("shards", metavar="SHARD.npz", nargs="+", help="every shard's output, in any order")
    p.set_defaults(func=run)


def merge_arrays(shards: list[dict[str, np.ndarray]], names: list[str]) -> dict[str, np.ndarray]:
    """One PREDICTIONS dict of the shards' rows in the whole set's order; CliError naming what does not fit
    (a file that is not a shard, another set's shard, a row missing or twice)."""
    for d, name in zip(shards, names):
        if "refine_row" not in d:
            raise CliError(f"{name}: not an output of trainer refine --shard (no 'refine_row')")
    total = {int(d["refine_rows_total"]) for d in shards}
    keys = {tuple(sorted(d)) for d in shards}
    if len(total) > 1 or len(keys) > 1:
        raise CliError(f"{', '.join(names)}: shards of different sets (row counts {sorted(total)} or arrays differ)")
    n = total.pop()
    ids = np.concatenate([d["refine_row"] for d in shards])
    counts = np.bincount(ids, minlength=n)
    if (counts != 1).any():
        bad = np.flatnonzero(counts != 1)
        what = "missing" if counts[bad[0]] == 0 else "in more than one shard"
        raise CliError(f"row {int(bad[0])} of {n} is {what} ({len(bad)} rows do not fit): give every shard once")
    order = np.argsort(ids, kind="stable")
    per_row = set(str(k) for k in shards[0]["refine_row_keys"]) | {k for k in shards[0] if k.startswith("refine_")}
    per_row -= {"refine_rows_total", "refine_row_keys"}
    out = {}
    for k in shards[0]:
        if k in ("refine_row", "refine_rows_total", "refine_row_keys"):
            continue
        if k in per_row:
            out[k] = np.concatenate([d[k] for d in shards])[order]
        else:
            if any(not np.array_equal(d[k], shards[0][k]) for d in shards[1:]):
                raise CliError(f"{', '.join(names)}: shards of different sets ('{k}' differs)")
            out[k] = shards[0][k]
    return out


def merge_summaries(summaries: list[dict]) -> dict:
    """Counts summed, every other number weighted by the shard's rows; the options and the rest of the
    first shard's (the shards ran with the same options)."""
    n = [s["n"] for s in summaries]
    out = _merged(summaries, n, SUMMED)
    out.pop("shard", None)
    out["shards"] = len(summaries)
    if all(isinstance(s.get("surrogate"), dict) for s in summaries):
        out["surrogate"] = _merged([s["surrogate"] for s in summaries], n, ())
    return out


def _merged(dicts: list[dict], n: list[int], summed) -> dict:
    """The first dict with its keys in ``summed`` summed over ``dicts`` and every other number weighted by
    ``n`` (None where any shard has None); the rest as the first has it."""
    out = dict(dicts[0])
    for k, v in dicts[0].items():
        if k in summed:
            out[k] = None if v is None else sum(d[k] for d in dicts)
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            vals = [d.get(k) for d in dicts]
            out[k] = None if any(x is None for x in vals) else float(np.average(vals, weights=n))
    return out


def run(args) -> int:
    from ..evaluation.predictions import PredictionsError, _read
    from ..refine.run import REPORT_KEYS, RefineResult, save_refined

    try:
        shards = [_read(Path(p)) for p in args.shards]
    except PredictionsError as exc:
        raise CliError(str(exc)) from None
    merged = merge_arrays(shards, args.shards)
    summaries = []
    for p in args.shards:
        j = Path(p).with_suffix(".json")
        if not j.is_file():
            raise CliError(f"{p}: no summary {j} beside it")
        summaries.append(json.loads(j.read_text()))
    report = {k: merged.pop(f"refine_{k}") for k in REPORT_KEYS}
    save_refined(RefineResult(merged, report, merge_summaries(summaries)), args.out)
    say(f"merged {len(shards)} shards, {len(merged['obj_name'])} rows: wrote {args.out} and its .csv and .json")
    return 0
