"""Fig. 8-style plots of the VLE report: VLE reward (Eq. 3) along expert
trajectories of each evaluation task, the first success marked.
Usage: plot_vle.py OUT_DIR (reads OUT_DIR/curves.json, writes PNGs there)."""
import json
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

out = sys.argv[1]
curves = json.load(open(os.path.join(out, "curves.json")))
tasks = list(curves)
fig, axes = plt.subplots(2, 4, figsize=(16, 6.5), sharex=True)
for ax, task in zip(axes.ravel(), tasks):
    for i, c in enumerate(curves[task]):
        r = c["reward"]
        line = ax.plot(range(len(r)), r, lw=1.2, label=f"expert {i + 1}")[0]
        if c["success_at"] is not None:
            ax.axvline(c["success_at"], color=line.get_color(), ls="--", lw=0.8)
    ax.set_title(task)
    ax.set_xlabel("time step")
    ax.grid(alpha=0.3)
axes[0][0].set_ylabel("VLE reward (cosine)")
axes[1][0].set_ylabel("VLE reward (cosine)")
axes[0][0].legend(fontsize=8)
fig.suptitle("roved VLE reward along Meta-World expert trajectories (dashed: first success); tasks unseen in pretraining")
fig.tight_layout()
fig.savefig(os.path.join(out, "vle-reward-expert.png"), dpi=110)
print(os.path.join(out, "vle-reward-expert.png"))
