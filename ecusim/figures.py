"""PNG figures of a run, in the spirit of the paper's Figs. 4-6."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from bus.protocol import FAULT, MODE_NAMES, NO_STATUS, Mode  # noqa: E402
from ecusim.result import RunResult  # noqa: E402


def write_figures(r: RunResult, folder: Path) -> list[Path]:
    """errors.png (Fig. 4: spacing and speed tracking error over time), std.png (Figs. 5-6:
    std per vehicle), modes.png (the mode each follower was in over time)."""
    folder.mkdir(parents=True, exist_ok=True)
    e, dv = r.spacing_error(), r.speed_error()
    n = r.followers
    cmap = plt.get_cmap("viridis")
    out = []

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for i in range(1, n + 1):
        c = cmap((i - 1) / max(1, n - 1))
        ax1.plot(r.t, e[:, i], color=c, lw=0.8, label=f"i={i}")
        ax2.plot(r.t, dv[:, i], color=c, lw=0.8)
    ax1.set_ylabel("spacing error e_i [m]")
    ax2.set_ylabel("speed error v_{i-1} - v_i [m/s]")
    ax2.set_xlabel("t [s]")
    ax1.legend(ncol=min(n, 9), fontsize=7, loc="upper right")
    ax1.set_title(f"{r.scenario.name}: tracking errors ({r.scenario.controller.label})")
    fig.tight_layout()
    out.append(folder / "errors.png")
    fig.savefig(out[-1], dpi=110)
    plt.close(fig)

    idx = np.arange(1, n + 1)
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.4))
    for ax, data, label in (
        (axes[0], np.std(e[:, 1:], axis=0), "std spacing error [m]"),
        (axes[1], np.std(dv[:, 1:], axis=0), "std speed error [m/s]"),
        (axes[2], np.std(r.v[:, 1:], axis=0), "std speed [m/s]"),
    ):
        ax.plot(idx, data, "o-")
        ax.set_xlabel("follower i")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[2].axhline(np.std(r.v[:, 0]), color="grey", ls="--", lw=0.8, label="leader")
    axes[2].legend(fontsize=8)
    fig.tight_layout()
    out.append(folder / "std.png")
    fig.savefig(out[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(9, 0.35 * n + 1.2))
    # CACC1..ACC, then the fail-safe FAULT and NONE (no status: crashed, hung, off the bus)
    colors = matplotlib.colors.ListedColormap(["#1a9850", "#91cf60", "#fee08b", "#d73027", "#7b3294", "#bdbdbd"])
    codes = r.mode[:, 1:].astype(np.int16)
    shown = np.where(codes == FAULT, 4, np.where(codes == NO_STATUS, 5, codes))
    ax.imshow(shown.T, aspect="auto", interpolation="nearest", cmap=colors, vmin=0, vmax=5,
              extent=(r.t[0], r.t[-1] + r.scenario.dt, n + 0.5, 0.5))
    ax.set_yticks(idx)
    ax.set_ylabel("follower i")
    ax.set_xlabel("t [s]")
    legend = [(m.value, m.name) for m in Mode] + [(shade, name) for shade, code, name in
                                                  ((4, FAULT, MODE_NAMES[FAULT]), (5, NO_STATUS, MODE_NAMES[NO_STATUS]))
                                                  if np.any(codes == code)]
    handles = [matplotlib.patches.Patch(color=colors(shade), label=name) for shade, name in legend]
    ax.legend(handles=handles, ncol=len(legend), fontsize=7, loc="upper center", bbox_to_anchor=(0.5, 1.25))
    fig.tight_layout()
    out.append(folder / "modes.png")
    fig.savefig(out[-1], dpi=110)
    plt.close(fig)
    return out
