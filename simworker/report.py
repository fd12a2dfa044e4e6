"""The paper's physics metrics over a set of results (DeepSimHO, Section 4.2).

- SD (cm): mean simulation displacement of the object origin (not clamped for simulated rows)
- SR (%): share of samples with SD below the profile's stability threshold (1 cm)
- CP (%): share of samples whose hand and object touch at the initial pose
- PD (cm): mean, over samples in contact, of the deepest hand vertex inside the object

Every prediction counts, so that two methods are always scored on the same samples: a row whose
simulation ``diverged`` or whose input was ``invalid`` (NaN, a degenerate part) is a prediction the
simulator cannot hold, counted as unstable with SD at the profile's cap (a free fall over the run,
``SimProfile.sd_cap_m``); its contact and penetration are those measured at the initial pose when there
are any (a diverged run), else none. Only rows with status ``error`` (the job could not run at all: an
unknown asset, a worker problem) say nothing about the prediction and are excluded. ``n`` is the number
of rows scored, ``failed`` how many of them failed, ``excluded`` how many were left out.
"""

from __future__ import annotations

import json

import numpy as np

from protocol import DEEPSIMHO_V1, STATUS_ERROR, STATUS_OK, SimProfile


def _profile_of(results: dict) -> SimProfile:
    text = results.get("profile_json")
    return SimProfile.from_dict(json.loads(str(text))) if text is not None and str(text) else DEEPSIMHO_V1


def physics_metrics(results: dict[str, np.ndarray], profile: SimProfile | None = None) -> dict[str, float]:
    """The metrics of RESULTS arrays (``simworker.results``); ``profile`` defaults to the one they name."""
    profile = profile or _profile_of(results)
    status = np.asarray(results["status"]).astype(str)
    scored = status != STATUS_ERROR
    ok = status == STATUS_OK
    n = int(scored.sum())
    sd = np.where(ok, results["displacement"], profile.sd_cap_m)[scored]
    stable = (results["stable"] & ok)[scored]
    contact = np.asarray(results["contact"], bool)[scored]
    pen = np.asarray(results["penetration"], float)[scored]
    in_contact = contact & np.isfinite(pen)
    return {
        "n": n,
        "failed": int((scored & ~ok).sum()),
        "excluded": int((~scored).sum()),
        "SD_cm": float(100 * sd.mean()) if n else float("nan"),
        "SR_pct": float(100 * stable.mean()) if n else float("nan"),
        "CP_pct": float(100 * contact.mean()) if n else float("nan"),
        "PD_cm": float(100 * pen[in_contact].mean()) if in_contact.any() else float("nan"),
    }


def format_metrics(m: dict[str, float]) -> str:
    head = f"{'n':>6} {'CP (%)':>8} {'PD (cm)':>8} {'SD (cm)':>8} {'SR (%)':>8}"
    row = f"{m['n']:>6} {m['CP_pct']:>8.2f} {m['PD_cm']:>8.2f} {m['SD_cm']:>8.2f} {m['SR_pct']:>8.2f}"
    notes = []
    if m.get("failed"):
        notes.append(f"{m['failed']} rows diverged or invalid, counted unstable")
    if m["excluded"]:
        notes.append(f"{m['excluded']} rows with status error, excluded")
    return f"{head}\n{row}" + (f"\n({'; '.join(notes)})" if notes else "")
