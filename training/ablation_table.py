"""The image ablation of the held-out tables: how much of the refinement's gain over init
is lost when every image is mid grey.

    bash training/eval_tables.sh                                   # as-is (default folder)
    IMAGE=grey EVAL_OUT=training/runs/eval-grey bash training/eval_tables.sh
    python3 training/ablation_table.py training/runs/eval-sigma-none training/runs/eval-grey

Per row (eval JSON `test-*.json` present in both folders): init, SD-tri, refine with the
images and with grey images (l2 = depth L1, m), and the share of refine's l2 gain over
init that grey images lose (`lost`); then the mean per noise model. A lost share of 0
means the network does not read the image; 1, that all of its gain comes from it.
"""

import json
import re
import sys
from pathlib import Path


def rows(folder):
    out = {}
    for p in sorted(Path(folder).glob("test-*.json")):
        m = re.match(r"test-(.+)-a(\d+)-p(\d+)-(none|slam|sfm)\.json", p.name)
        if m:
            out[p.name] = (m.group(1), int(m.group(2)), int(m.group(3)), m.group(4), json.loads(p.read_text()))
    return out


def main():
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    photo, grey = rows(sys.argv[1]), rows(sys.argv[2])
    common = sorted(set(photo) & set(grey), key=lambda k: (photo[k][0], photo[k][3], photo[k][1], photo[k][2]))
    if not common:
        raise SystemExit("no lane evaluated in both folders")
    print("| area | alt m | tilt | noise | SD-tri l2 | init l2 | refine l2 | refine l2, grey | gain | gain, grey | lost |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    per_noise = {}
    for k in common:
        area, alt, tilt, noise, r = photo[k]
        rg = grey[k][4]
        i, f, fg = r["init_1024"]["l1_m"], r["refine_1024"]["l1_m"], rg["refine_1024"]["l1_m"]
        if rg["init_1024"]["l1_m"] != i:
            raise SystemExit(f"{k}: init differs between the folders (another flight or build?)")
        sd = r.get("sdtri", {}).get("l1_m", float("nan"))
        gain, gain_g = 1 - f / i, 1 - fg / i
        lost = (gain - gain_g) / gain if abs(gain) > 1e-9 else float("nan")
        per_noise.setdefault(noise, []).append((gain, gain_g))
        print(f"| {area} | {alt} | {tilt} | {noise} | {sd:.3f} | {i:.3f} | {f:.3f} | {fg:.3f} | {100 * gain:+.1f} % | "
              f"{100 * gain_g:+.1f} % | {lost:+.2f} |")
    print()
    for noise, v in sorted(per_noise.items()):
        gain = sum(a for a, _ in v) / len(v)
        gain_g = sum(b for _, b in v) / len(v)
        lost = (gain - gain_g) / gain if abs(gain) > 1e-9 else float("nan")
        print(f"{noise} ({len(v)} rows): mean gain over init {100 * gain:+.1f} % with images, "
              f"{100 * gain_g:+.1f} % grey: grey loses {lost:.2f} of the gain")


if __name__ == "__main__":
    main()
