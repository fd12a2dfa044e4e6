"""``trainer status``: the live pool (workers, pool clients, training runs) from their JSON topics."""

from __future__ import annotations

import json

from .common import add_parser, add_transport_args, check_transport


def register(sub) -> None:
    p = add_parser(sub, "status", "print the live pool: workers, pool clients and training runs")
    add_transport_args(p, local=False)
    p.add_argument("--timeout", type=float, default=2.0, metavar="S", help="how long to wait for answers (s)")
    p.add_argument("--json", action="store_true", help="print the raw JSON")
    p.set_defaults(func=run)


def _get_json(session, key: str, timeout_s: float) -> list[dict]:
    out = []
    for reply in session.get(key, timeout=timeout_s):
        if reply.ok is not None:
            try:
                out.append(json.loads(reply.ok.payload.to_bytes()))
            except ValueError:
                pass
    return out


def run(args) -> int:
    from protocol import Keys
    from simworker.transport import open_session

    check_transport(args)
    keys = Keys(args.namespace)
    session = open_session("client", args.connect or [], (), args.zenoh_config, retry_s=args.connect_timeout)
    try:
        workers = sorted(_get_json(session, keys.all_workers_stats, args.timeout), key=lambda w: w["worker_id"])
        clients = sorted(_get_json(session, keys.all_clients_stats, args.timeout), key=lambda c: c["client_id"])
        runs = sorted(_get_json(session, keys.all_train_metrics, args.timeout), key=lambda r: r["run_id"])
        held = {}  # the quarantine records the clients hold (each answers its own): one per worker
        for r in _get_json(session, keys.all_quarantines, args.timeout):
            if isinstance(r, dict) and r.get("quarantined") is True and isinstance(r.get("worker_id"), str):
                held.setdefault(r["worker_id"], r)
    finally:
        session.close()
    quarantines = [held[w] for w in sorted(held)]
    if args.json:
        print(json.dumps({"workers": workers, "clients": clients, "trainings": runs, "quarantines": quarantines},
                         indent=2))
        return 0
    print(format_status(keys.prefix, workers, clients, runs, quarantines))
    return 0


def _ms(x) -> str:
    return "-" if x is None else f"{1e3 * x:.1f}"


def format_status(prefix: str, workers: list[dict], clients: list[dict], runs: list[dict] = (),
                  quarantines: list[dict] = ()) -> str:
    lines = [f"{prefix}: {len(workers)} workers, {len(clients)} pool clients", ""]
    head = (f"{'worker':<34} {'jobs':>7} {'errors':>6} {'labels/s':>9} {'p50 ms':>7} {'p95 ms':>7} "
            f"{'busy':>5} {'queue':>5} {'assets h/m':>10} {'uptime':>8}  cpu")
    lines.append(head)
    for w in workers:
        lines.append(
            f"{w['worker_id']:<34} {w['jobs']:>7} {w['errors']:>6} {w['labels_per_s']:>9.1f} "
            f"{_ms(w['latency_p50_s']):>7} {_ms(w['latency_p95_s']):>7} {100 * w['busy_fraction']:>4.0f}% "
            f"{w['queue_depth']:>5} {w['asset_hits']:>5}/{w['asset_misses']:<4} {w['uptime_s']:>7.0f}s  "
            f"{w.get('cpu_model', '-')}")
    if clients:
        lines += ["", f"{'client':<34} {'workers':>7} {'queue':>7} {'in flight':>9} {'done':>8} {'failed':>6} "
                      f"{'retries':>7} {'labels/s':>9}"]
        for c in clients:
            lines.append(f"{c['client_id']:<34} {c['workers']:>7} {c['queue_depth']:>7} {c['in_flight_batches']:>9} "
                         f"{c['done']:>8} {c['failed']:>6} {c['retries']:>7} {c['labels_per_s']:>9.1f}")
    for c in clients:
        if c.get("audit"):
            lines += ["", format_audit(c["client_id"], c["audit"])]
    if quarantines:
        lines += ["", f"{len(quarantines)} workers quarantined on the mesh (trainer quarantine lift WORKER_ID ends one):"]
        for r in quarantines:
            lines.append(f"  {r['worker_id']} by {r.get('by') or '?'}: {r.get('reason') or '?'}")
    if runs:
        lines += ["", f"{'training':<34} {'step':>7} {'stage':>7} {'loss':>9} {'DeepSim AE mm':>14} {'waited':>7}"]
        for r in runs:
            fmt = lambda k, f: format(r[k], f) if isinstance(r.get(k), (int, float)) else "-"  # noqa: E731
            lines.append(f"{r['run_id']:<34} {fmt('step', 'd'):>7} {r.get('stage', '-'):>7} {fmt('loss', '.4g'):>9} "
                         f"{fmt('deepsim_ae_mm', '.2f'):>14} {fmt('waited_fraction', '.1%'):>7}")
    return "\n".join(lines)


def format_audit(client_id: str, a: dict) -> str:
    """A pool client's audit (trainer/labels/audit.py): the pairs compared and how they agreed, the disagreements,
    the extra simulations, and a line per quarantined worker."""
    mm = lambda m: "-" if m is None else f"{1e3 * m:.3f}"  # noqa: E731
    side = "-" if a.get("same_side_fraction") is None else f"{100 * a['same_side_fraction']:.2f}%"
    lines = [f"audit of {client_id}: {a['audited']} labels audited ({100 * a['fraction']:g}% sampled, "
             f"{a['skipped']} skipped), {a['agreed']} agreed, {a['disagreed']} disagreed ({a['refereed']} refereed, "
             f"{a['unresolved']} unresolved); same side {side}, |dSD| median {mm(a['dsd_median_m'])} mm, "
             f"p95 {mm(a['dsd_p95_m'])} mm (tolerance {mm(a['sd_tolerance_m'])} mm or "
             f"{100 * a.get('sd_rel_tolerance', 0):g}%); extra simulations "
             f"{a['extra_sims']} ({a['cost_pct']:.2f}% of labels); {len(a['quarantined'])} quarantined"]
    if a.get("cannot_act"):
        lines.append(f"  the audit cannot act: {a['cannot_act']}")
    for wid in a["quarantined"]:
        w = a["workers"].get(wid, {})
        lines.append(f"  QUARANTINED {wid} (host {w.get('host') or '?'}, pid {w.get('pid') or '?'}, "
                     f"CPU {w.get('cpu_model') or '?'}, {w.get('simulator') or '?'}): {w.get('disagreements', '?')} "
                     f"disagreements in {w.get('audited', '?')} audits; {a['relabelled']} labels simulated again")
    return "\n".join(lines)
