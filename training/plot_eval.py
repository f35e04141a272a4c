"""Figure of the held-out evaluation: refine's gain over init (l2 and l3) by altitude,
one line per area and tilt, one column per noise model, from the JSONs eval_tables.sh
wrote.

    training/.venv/bin/python training/plot_eval.py training/runs/eval-sigma-none training/docs/eval_gain.png
"""

import json
import pathlib
import re
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main():
    src, dst = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
    rows = {}
    for p in src.glob("test-*.json"):
        m = re.match(r"test-(.+)-a(\d+)-p(\d+)-(none|slam|sfm)\.json", p.name)
        if not m:
            continue
        r = json.loads(p.read_text())
        i, f = r["init_1024"], r["refine_1024"]
        key = (m.group(4), m.group(1), int(m.group(3)))
        rows.setdefault(key, []).append((
            int(m.group(2)),
            100 * (1 - f["l1_m"] / i["l1_m"]),
            100 * (1 - f["chamfer_m2"] / i["chamfer_m2"]),
        ))
    noises = ["none", "slam", "sfm"]
    fig, ax = plt.subplots(2, 3, figsize=(15, 8), sharex=True)
    for col, noise in enumerate(noises):
        for (n, area, tilt), pts in sorted(rows.items()):
            if n != noise:
                continue
            pts.sort()
            alts = [p[0] for p in pts]
            style = "-" if tilt == 0 else "--"
            ax[0, col].plot(alts, [p[1] for p in pts], style, marker="o", label=f"{area} {tilt} deg")
            ax[1, col].plot(alts, [p[2] for p in pts], style, marker="o", label=f"{area} {tilt} deg")
        for r, what in enumerate(["l2 (depth L1)", "l3 (Chamfer)"]):
            ax[r, col].axhline(0, color="black", lw=0.8)
            ax[r, col].set_title(f"noise {noise}: refine gain over init, {what} (%)")
            ax[r, col].set_xscale("log")
            ax[r, col].set_xticks([35, 70, 100, 150])
            ax[r, col].set_xticklabels(["35", "70", "100", "150"])
            ax[r, col].set_xticks([], minor=True)  # no log-scale minor labels (4x10^1)
        ax[1, col].set_xlabel("altitude (m)")
    ax[0, 0].legend(fontsize=7)
    points = json.loads(next(src.glob("test-*.json")).read_text()).get("points", "?")
    fig.suptitle(f"held-out test areas, {points} points, guarded refinement ({src.name})")
    fig.tight_layout()
    dst.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(dst, dpi=100)
    print(f"wrote {dst}")


if __name__ == "__main__":
    main()
