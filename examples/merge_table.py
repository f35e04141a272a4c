#!/usr/bin/env python3
"""The tables of examples/merge-sweep.sh, from the eval --merge JSONs in a folder
(FLIGHT-eEVERY-fill.json, and FLIGHT-eEVERY-nofill.json where the sweep ran it):

1. accuracy per flight and --every: stacking, the shipped merge and the used keyframes'
   own local meshes (each in its own view), with the merge's change against stacking;
2. what a person sees from above, per flight and --every where the sweep also ran
   --no-fill: holes without and with the fill, fins, vertices outside the true height
   range, double layers and the merge's cost;
3. what the shipped merge's steps did over each flight (`merge_steps`, in JSONs that
   have it): local faces cut, stitch and closing faces, faces the fill restored, faces
   left out as islands, pits lifted."""
import glob
import json
import os
import sys


def load(path):
    with open(path) as f:
        return json.load(f)


def runs(folder):
    """(flight, every, shipped JSON, no-fill JSON or None), by flight then every."""
    out = []
    for fill_path in glob.glob(os.path.join(folder, "*-e*-fill.json")):
        name = os.path.basename(fill_path)[: -len("-fill.json")]
        flight, every = name.rsplit("-e", 1)
        nofill_path = fill_path.replace("-fill.json", "-nofill.json")
        nofill = load(nofill_path) if os.path.exists(nofill_path) else None
        out.append((flight, int(every), load(fill_path), nofill))
    return sorted(out, key=lambda r: (r[0], r[1]))


def change(a, b):
    return f"{100 * (a / b - 1):+.1f} %"


def accuracy_table(rows):
    print("| flight | every | stacking l2 / Ch / Ch faces | merge l2 / Ch / Ch faces | local l2 / Ch | "
          "merge vs stacking: l2 / Ch / Ch faces |")
    print("|---|---|---|---|---|---|")
    for flight, every, a, _ in rows:
        st, m, loc = a["stacking"], a["merge"], a["per_frame_local"]
        print(
            f"| {flight} | {every} | "
            f"{st['l1_m']:.2f} / {st['chamfer_m2']:.2f} / {st['chamfer_faces_m2']:.2f} | "
            f"{m['l1_m']:.2f} / {m['chamfer_m2']:.2f} / {m['chamfer_faces_m2']:.2f} | "
            f"{loc['l1_m']:.2f} / {loc['chamfer_m2']:.2f} | "
            f"{change(m['l1_m'], st['l1_m'])} / {change(m['chamfer_m2'], st['chamfer_m2'])} / "
            f"{change(m['chamfer_faces_m2'], st['chamfer_faces_m2'])} |"
        )


def above_table(rows):
    print("| flight | every | holes (m2, largest) no fill | holes (m2, largest) fill | edge m2 no fill / fill | "
          "fin area % stacking / merge (hidden) | vertices > 2 m outside stacking / merge (hidden) | max outside m merge | "
          "layers merge no fill / fill | ms median no fill / fill |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for flight, every, a, b in rows:
        if b is None:
            continue
        st, m, m0 = a["stacking"], a["merge"], b["merge"]
        h, h0 = m["holes"], m0["holes"]
        f, fs = m["fins"], st["fins"]
        print(
            f"| {flight} | {every} | "
            f"{h0['interior_holes']} ({h0['interior_hole_area_m2']:.0f}, {h0['largest_interior_hole_m2']:.0f}) | "
            f"{h['interior_holes']} ({h['interior_hole_area_m2']:.0f}, {h['largest_interior_hole_m2']:.0f}) | "
            f"{h0['uncovered_edge_area_m2']:.0f} / {h['uncovered_edge_area_m2']:.0f} | "
            f"{100 * fs['fin_area_frac']:.2f} / {100 * f['fin_area_frac']:.2f} ({100 * f['fin_area_hidden_frac']:.2f}) | "
            f"{fs['vertices_outside_height_range']} / {f['vertices_outside_height_range']} ({f['vertices_outside_hidden']}) | "
            f"{f['max_outside_height_m']:.1f} | "
            f"{100 * m0['double_layer_mean_frac']:.2f} / {100 * m['double_layer_mean_frac']:.2f} % | "
            f"{m0['merge_ms_median']:.0f} / {m['merge_ms_median']:.0f} |"
        )


def steps_table(rows):
    rows = [r for r in rows if "merge_steps" in r[2]["merge"]]
    if not rows:
        return
    print()
    print("| flight | every | local faces cut | stitch + closing faces | restored by the fill | "
          "left out as islands | pits lifted |")
    print("|---|---|---|---|---|---|---|")
    for flight, every, a, _ in rows:
        s = a["merge"]["merge_steps"]
        print(
            f"| {flight} | {every} | {s['removed_local_faces']} | {s['stitched_faces']} | "
            f"{s['restored_local_faces']} | {s['dropped_island_faces']} | {s['lifted_pits']} |"
        )


def main(folder):
    rows = runs(folder)
    accuracy_table(rows)
    print()
    above_table(rows)
    steps_table(rows)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "target/merge-sweep")
