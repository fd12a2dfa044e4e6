"""PNG plots of a run: losses over steps, SD histograms, stability-gradient norms."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_history(history: list[dict], out_dir: str | Path) -> list[Path]:
    plt = _plt()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    series = {k: [(r["step"], r[k]) for r in history if k in r and np.isfinite(r[k])]
              for k in ("loss", "hand", "o2", "uvd", "deepsim_loss", "deepsim_ae_pred_mm", "sim_sd_pred_cm",
                        "stab_grad_norm")}
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for k in ("loss", "hand", "o2", "uvd"):
        if series[k]:
            axes[0].plot(*zip(*series[k]), label=k, lw=1)
    axes[0].set_yscale("log")
    axes[0].set_title("base network losses")
    for k in ("deepsim_loss",):
        if series[k]:
            axes[1].plot(*zip(*series[k]), label="DeepSim loss (m)", lw=1)
    if series["deepsim_ae_pred_mm"]:
        axes[1].plot(*zip(*[(s, v / 1000) for s, v in series["deepsim_ae_pred_mm"]]),
                     label="DeepSim error on new predictions, before learning them (m)", lw=1)
    if series["sim_sd_pred_cm"]:
        axes[1].plot(*zip(*[(s, v / 100) for s, v in series["sim_sd_pred_cm"]]), label="simulated SD of predictions (m)",
                     lw=1)
    axes[1].set_title("DeepSim and simulated stability")
    if series["stab_grad_norm"]:
        axes[2].plot(*zip(*series["stab_grad_norm"]), lw=1)
        axes[2].set_yscale("log")
    axes[2].set_title("stability gradient norm |dL_s/dq0|")
    for ax in axes:
        ax.set_xlabel("step")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.tight_layout()
    p = out / "training.png"
    fig.savefig(p, dpi=90)
    plt.close(fig)
    paths.append(p)
    return paths


def plot_sd_histograms(sds: dict[str, np.ndarray], path: str | Path, threshold_m: float | None = None) -> Path:
    """Histograms of simulated SDs; the dashed line is the stability threshold (default: the default
    profile's)."""
    if threshold_m is None:
        from protocol import DEEPSIMHO_V1

        threshold_m = DEEPSIMHO_V1.stable_threshold_m
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    bins = np.concatenate([[0], np.logspace(-3.5, 0, 30)])
    for name, sd in sds.items():
        ax.hist(np.clip(sd[np.isfinite(sd)], 0, 1), bins=bins, histtype="step", lw=1.5, label=name)
    ax.axvline(threshold_m, color="k", ls="--", lw=1, label=f"{100 * threshold_m:g} cm (stable)")
    ax.set_xscale("symlog", linthresh=1e-3)
    ax.set_xlabel("simulated displacement SD (m)")
    ax.set_ylabel("samples")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return Path(path)
