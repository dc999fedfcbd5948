"""The training curves of a checkpoint as a PNG (its metadata JSON in, a figure out)."""

from __future__ import annotations

import json
from pathlib import Path


def plot_training(metadata_path, out=None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metadata_path = Path(metadata_path)
    meta = json.loads(metadata_path.read_text())
    curve = meta["planner"]["curve"] if "planner" in meta else meta["curve"]
    guidance = (meta.get("guidance") or {}).get("curve", [])
    curve = curve + guidance  # stage 3 (guidance) goes on from stage 2's last epoch
    epochs = list(range(1, len(curve) + 1))
    figure, (losses, errors) = plt.subplots(1, 2, figsize=(9, 3.4), dpi=100)
    losses.plot(epochs, [row["train_loss"] for row in curve], "o-", label="train")
    losses.plot(epochs, [row["val_loss"] for row in curve], "s-", label="held-out")
    losses.set(xlabel="epoch", ylabel="loss", title="planner loss" if "planner" in meta else "L1 loss")
    errors.plot(epochs, [row["val_ade"] for row in curve], "o-", label="ADE")
    errors.plot(epochs, [row["val_fde"] for row in curve], "s-", label="FDE")
    errors.set(xlabel="epoch", ylabel="m", title="held-out displacement error of the plan")
    for axes in (losses, errors):
        if guidance:
            axes.axvline(len(curve) - len(guidance) + 0.5, color="grey", linestyle=":", label="stage 3 from here")
        axes.grid(alpha=0.3)
        axes.legend()
    figure.tight_layout()
    out = Path(out) if out else metadata_path.with_name(metadata_path.stem + "_training.png")
    figure.savefig(out)
    plt.close(figure)
    return out
