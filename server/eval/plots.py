"""The paper's figures for one scene: Chamfer boxplots per observation (ablations and baselines, as the paper's
two figure sets) and the likelihood of the truth per observation.

Boxes follow the paper's caption: the mean (white diamond), the middle quartiles (the coloured box) and the
outer quartiles without outliers (whiskers at 1.5 IQR, fliers hidden); where no valid particle is left, no box.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from server.eval.config import ABLATIONS, BASELINES, VARIANTS
from server.eval.results import Results

COLOURS = {
    "clasp": "#2ca02c",
    "clasp_ignore_prior": "#9467bd",
    "clasp_accept_failed": "#d62728",
    "clasp_no_disambiguation": "#8c564b",
    "clasp_replenish": "#17becf",
    "rejection": "#ff7f0e",
    "soft_rejection": "#e377c2",
    "direct_edit": "#7f7f7f",
    "ood": "#bcbd22",
    "clasp_vae_gan": "#1f77b4",
}
CM = 100.0  # metres -> cm on every axis


def _xlabels(results: Results, scene: str, observations: list[int]) -> list[str]:
    return [f"{k}\n({results.contacts_label(scene, k)} c)" for k in observations]


def _panel(ax: plt.Axes, results: Results, scene: str, variants: list[str], title: str) -> None:
    observations = results.observations(scene)
    width = 0.8 / max(1, len(variants))
    for i, v in enumerate(variants):
        data, pos = [], []
        for x, k in enumerate(observations):
            c = results.cell(scene, v, k)
            values = c.values() if c else []
            if values:
                data.append(np.asarray(values) * CM)
                pos.append(x - 0.4 + width * (i + 0.5))
        if data:
            bp = ax.boxplot(
                data,
                positions=pos,
                widths=width * 0.9,
                patch_artist=True,
                showfliers=False,
                showmeans=True,
                manage_ticks=False,
                meanprops={"marker": "D", "markerfacecolor": "white", "markeredgecolor": "black", "markersize": 3},
                medianprops={"color": "black", "linewidth": 0.8},
                whiskerprops={"linewidth": 0.8},
                capprops={"linewidth": 0.8},
            )
            for patch in bp["boxes"]:
                patch.set_facecolor(COLOURS[v])
                patch.set_alpha(0.85)
        ax.plot([], [], "s", color=COLOURS[v], label=VARIANTS[v].label)  # legend entry even with no box at all
    ax.set_xticks(range(len(observations)), _xlabels(results, scene, observations))
    ax.set_xlim(-0.6, len(observations) - 0.4)
    ax.set_ylabel("Chamfer distance (cm)")
    ax.set_title(title, fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    if variants:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    else:  # a run of some methods only (`--methods`): say so rather than leave an empty frame
        ax.text(0.5, 0.5, "none of these methods was run", transform=ax.transAxes, ha="center", color="grey")


def boxplot(results: Results, scene: str, path: Path, subtitle: str = "") -> Path:
    """`path`: two panels, ablations over baselines, CD of valid particles by observation (x: index, contacts)."""
    present = set(results.variants(scene))
    fig, axes = plt.subplots(2, 1, figsize=(12, 8), sharex=True)
    _panel(axes[0], results, scene, [v for v in ABLATIONS if v in present], "Ablations")
    _panel(axes[1], results, scene, [v for v in BASELINES if v in present], "Baselines")
    axes[1].set_xlabel("observation (contacts so far)")
    fig.suptitle(f"{scene}: Chamfer distance of valid particles to the truth{subtitle}", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def likelihood_plot(results: Results, scene: str, path: Path, subtitle: str = "") -> Path:
    """`path`: the likelihood of the truth (mean over particles of 1/CD, 1/cm) per observation and variant."""
    observations = results.observations(scene)
    fig, ax = plt.subplots(figsize=(10, 4.5))
    for v in results.variants(scene):
        ys = [(results.cell(scene, v, k).likelihood() / CM if results.cell(scene, v, k) else np.nan)
              for k in observations]  # fmt: skip
        style = "-" if VARIANTS[v].family == "pssnet" and v.startswith("clasp") else "--"
        ax.plot(range(len(observations)), ys, style, marker="o", ms=3, color=COLOURS[v], label=VARIANTS[v].label)
    ax.set_xticks(range(len(observations)), _xlabels(results, scene, observations))
    ax.set_xlabel("observation (contacts so far)")
    ax.set_ylabel("likelihood of the truth: mean 1/CD (1/cm)")
    ax.set_title(f"{scene}: likelihood of the true shape under the belief{subtitle}", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
