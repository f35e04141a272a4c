#!/usr/bin/env python3
"""The table of examples/merge-sweep.sh: one row per flight and --every, from the eval
--merge JSONs (FLIGHT-eEVERY-fill.json and FLIGHT-eEVERY-nofill.json)."""
import glob
import json
import os
import sys


def row(path):
    with open(path) as f:
        return json.load(f)


def main(folder):
    print("| flight | every | stacking l2 / Ch | merge no fill l2 / Ch | merge l2 / Ch | Ch vs stacking | l2 vs stacking | "
          "holes (m2, largest) no fill | holes (m2, largest) fill | edge m2 no fill / fill | "
          "fin area % stacking / merge | vertices > 2 m outside stacking / merge | layers merge no fill / fill |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for fill_path in sorted(glob.glob(os.path.join(folder, "*-e*-fill.json"))):
        name = os.path.basename(fill_path)[: -len("-fill.json")]
        flight, every = name.rsplit("-e", 1)
        nofill_path = fill_path.replace("-fill.json", "-nofill.json")
        if not os.path.exists(nofill_path):
            continue
        a, b = row(fill_path), row(nofill_path)
        st, m, m0 = a["stacking"], a["merge"], b["merge"]
        h, h0 = m["holes"], m0["holes"]
        print(
            f"| {flight} | {every} | {st['l1_m']:.2f} / {st['chamfer_m2']:.2f} | "
            f"{m0['l1_m']:.2f} / {m0['chamfer_m2']:.2f} | "
            f"{m['l1_m']:.2f} / {m['chamfer_m2']:.2f} | {100 * (m['chamfer_m2'] / st['chamfer_m2'] - 1):+.1f} % | "
            f"{100 * (m['l1_m'] / st['l1_m'] - 1):+.1f} % | "
            f"{h0['interior_holes']} ({h0['interior_hole_area_m2']:.0f}, {h0['largest_interior_hole_m2']:.0f}) | "
            f"{h['interior_holes']} ({h['interior_hole_area_m2']:.0f}, {h['largest_interior_hole_m2']:.0f}) | "
            f"{h0['uncovered_edge_area_m2']:.0f} / {h['uncovered_edge_area_m2']:.0f} | "
            f"{100 * st['fins']['fin_area_frac']:.2f} / {100 * m['fins']['fin_area_frac']:.2f} | "
            f"{st['fins']['vertices_outside_height_range']} / {m['fins']['vertices_outside_height_range']} | "
            f"{100 * m0['double_layer_mean_frac']:.2f} / {100 * m['double_layer_mean_frac']:.2f} % |"
        )


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "target/merge-sweep")
