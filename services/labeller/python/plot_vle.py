"""Fig. 8-style plots of the VLE report: VLE reward (Eq. 3) along expert
trajectories of each evaluation task, the first success marked; with a
run's adapters, a second row per task with the adapted reward (Eq. 5).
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
adapted = any("adapted" in c for t in tasks for c in curves[t])
kinds = [("reward", "frozen")] + ([("adapted", "adapted")] if adapted else [])
cols = min(4, len(tasks))
per = (len(tasks) + cols - 1) // cols
rows = per * len(kinds)
fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.3 * rows), sharex=True, squeeze=False)
for k, (key, label) in enumerate(kinds):
    for j, task in enumerate(tasks):
        ax = axes[per * k + j // cols][j % cols]
        for i, c in enumerate(curves[task]):
            r = c.get(key)
            if r is None:
                continue
            line = ax.plot(range(len(r)), r, lw=1.2, label=f"expert {i + 1}")[0]
            if c["success_at"] is not None:
                ax.axvline(c["success_at"], color=line.get_color(), ls="--", lw=0.8)
        ax.set_title(f"{task} ({label})")
        ax.set_xlabel("time step")
        ax.grid(alpha=0.3)
    for r in range(per):
        axes[per * k + r][0].set_ylabel(f"{label} VLE reward")
axes[0][0].legend(fontsize=8)
fig.suptitle("roved VLE reward along Meta-World expert trajectories\n(dashed: first success; tasks unseen in pretraining)", fontsize=10 if cols < 4 else 12)
fig.tight_layout()
fig.savefig(os.path.join(out, "vle-reward-expert.png"), dpi=110)
print(os.path.join(out, "vle-reward-expert.png"))
