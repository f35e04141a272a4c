"""Calibrates the refinement guard (services/geometry/src/guard.rs) on the validation
flights, the noiseless training flights and the harm lanes, never on the test flights.

    python3 training/calibrate_guard.py [--data training/data] [--out training/runs/guard]

Runs `terrainmesh eval --methods init,refine` through the workers' pipeline for a grid of
anchoring rules (`--guard-anchor-rel`: the relative keypoint misfit of the initialized
mesh under which a vertex keeps its initialized position; `--guard-anchor-radius`, grid
spacings; `--guard-anchor-worse-rel`: also where init fits within it and the refinement
fits worse; `--guard-anchor-fill-rel`: keypoint-less vertices whose neighbours were
anchored fitting within it; `--guard-anchor-worse-gate-rel`: the worse rule only on
keyframes whose init median residual is at most it), frame-rule ratios
(`--guard-max-ratio`, keep init when the refined keypoint residual exceeds the ratio times
init's), the sigma excess rule (`--guard-sigma-excess-max`: with sigmas, keep init when
the refined residual exceeds init's by more than that many median relative sigmas) and
despiking (`--guard-despike-max-stretch`: of every face stretched beyond that many times
its initialized projected area, the vertex that moved furthest goes to its neighbours'
mean) on:
- the validation flights (`{plazanueva,procedural-21}-*`: random poses over 25-200 m and
  0-25 degrees, all noise models, both point counts, with and without sigmas), which
  measure the gain (l2, and l3 so that l2 is not bought with Chamfer), and
- the noiseless training flights of the real areas (`{autzen,france,delft,sevilla}-none`)
  and the harm lanes (`harm-*`: noiseless lanes at 35 and 70 m, nadir and 15 degrees,
  over the same training regions, never exported for training), which only check "do no
  harm": validation has no large flat fields with exact keypoints, where the network's
  centimetre offsets cost most (France's 2 cm init), and a random-pose flight's mean
  hides a loss at one altitude.
A setting is admissible when every noiseless flight (with and without sigmas) stays
within `--max-noiseless-loss` (default 2 %: a margin under the issue's 5 %, because a 5 %
calibration gave -13 % on a test row) of init, and its noisy l3 gain is within
`--l3-tolerance` points of the best admissible one. Among the admissible settings whose
mean l2 gain over the noisy validation flights is within `--gain-tolerance` points of the
best (default 0), the chosen one has the smallest noiseless loss (ties, to 0.1 point: the higher gain). Two evaluations at a time; standard
library only. `TM` picks the binary (default target/release/terrainmesh).
"""

import argparse
import json
import os
import pathlib
import subprocess
from concurrent.futures import ThreadPoolExecutor

TM = os.environ.get("TM", "target/release/terrainmesh")
# (anchor_rel, anchoring radius in grid spacings, frame-rule ratio, worse_rel, fill_rel,
#  worse_gate_rel, sigma_excess_max, despike max_stretch)
INF = float("inf")
# The settings the previous calibrations left in contention (training/README.md has the
# wider grids they came from: every anchor_rel from 0 to 0.004, radius 2, frame ratio 2).
GRID = [(0.0, 1.0, INF, 0.0, 0.0, INF, INF, INF), (1e-3, 1.0, INF, 0.0, 0.0, INF, INF, INF),
        (2e-3, 1.0, INF, 0.0, 0.0, INF, INF, INF)]
GRID += [(a, 1.0, INF, w, f, INF, INF, INF) for a, w, f in
         ((1e-3, 0.0, 5e-4), (1e-3, 3e-3, 1e-4), (1e-3, 1e-2, 1e-4), (2e-3, 0.0, 5e-4),
          (2e-3, 3e-3, 5e-4), (2e-3, 1e-2, 5e-4))]
# The worse rule only on keyframes whose keypoints look accurate (init's median residual
# at most the gate).
GRID += [(2e-3, 1.0, INF, w, 5e-4, gate, INF, INF) for w in (3e-3, 1e-2, 3e-2, 1e-1)
         for gate in (5e-4, 1e-3, 2e-3)]
# With sigmas: keep init when the refinement leaves the keypoints by more than this many
# of their reported sigmas (frames without sigmas are unaffected).
GRID += [(2e-3, 1.0, INF, 0.0, 5e-4, INF, e, INF) for e in (0.5, 1.0, 2.0, 3.0, 5.0)]
# Despiking: of every face the refinement stretched beyond this many times its initialized
# projected area, the vertex that moved furthest in the image goes to its neighbours' mean.
GRID += [(2e-3, 1.0, INF, 0.0, 5e-4, INF, INF, k) for k in (1.5, 2.0, 3.0, 4.0, 6.0, 9.0, 16.0)]
# Despiking with the worse rule on keyframes whose keypoints look accurate.
GRID += [(2e-3, 1.0, INF, w, 5e-4, 5e-4, INF, 2.0) for w in (3e-3, 3e-2, 1e-1, 1.0)]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--data", default="training/data")
    p.add_argument("--out", default="training/runs/guard")
    p.add_argument("--model", default=None)
    p.add_argument("--max-frames", type=int, default=10, help="frames per flight")
    p.add_argument("--max-noiseless-loss", type=float, default=2.0,
                   help="largest l2 loss (%%) any noiseless flight may take (a margin under the issue's 5 %%)")
    p.add_argument("--l3-tolerance", type=float, default=1.0,
                   help="noisy validation l3 gain (points) a setting may lose against the best admissible one")
    p.add_argument("--gain-tolerance", type=float, default=0.0,
                   help="noisy validation gain (points) traded for a smaller noiseless loss")
    a = p.parse_args()
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    flights = pathlib.Path(a.data, "flights")
    val = sorted(f for f in flights.iterdir() if f.name.startswith(("plazanueva-", "procedural-21-")))
    harm = sorted(f for f in flights.iterdir()
                  if f.name in ("autzen-none", "france-none", "delft-none", "sevilla-none")
                  or f.name.startswith("harm-"))
    jobs = []
    for f in val + harm:
        counts = sorted(int(d.name.split("_")[1]) for d in f.glob("Pcds_*"))
        for sigma in ("none", "given"):
            for n in counts:
                for anchor, radius, ratio, worse, fill, gate, excess, despike in GRID:
                    tag = (f"a{anchor:g}-r{ratio:g}" + ("" if radius == 1.0 else f"-d{radius:g}")
                           + ("" if worse == 0.0 else f"-w{worse:g}") + ("" if fill == 0.0 else f"-f{fill:g}")
                           + ("" if gate == INF else f"-g{gate:g}") + ("" if excess == INF else f"-s{excess:g}")
                           + ("" if despike == INF else f"-k{despike:g}"))
                    js = out / f"{f.name}-{n}-{sigma}-{tag}.json"
                    jobs.append((f, n, sigma, (anchor, radius, ratio, worse, fill, gate, excess, despike), js,
                                 f in val))

    def run(job):
        f, n, sigma, (anchor, radius, ratio, worse, fill, gate, excess, despike), js, _ = job
        if not js.exists():
            cmd = [TM, "eval", "--dataset", str(f), "--methods", "init,refine", "--points", str(n),
                   "--sigma", sigma, "--max-frames", str(a.max_frames), "--guard-anchor-rel",
                   str(anchor), "--guard-anchor-radius", str(radius), "--guard-max-ratio", str(ratio),
                   "--guard-anchor-worse-rel", str(worse), "--guard-anchor-fill-rel", str(fill),
                   "--guard-anchor-worse-gate-rel", str(gate), "--guard-sigma-excess-max", str(excess),
                   "--guard-despike-max-stretch", str(despike), "--json", str(js)]
            if a.model:
                cmd += ["--model", a.model]
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return job

    with ThreadPoolExecutor(2) as pool:
        list(pool.map(run, jobs))
    results = {}
    for f, n, sigma, key, js, is_val in jobs:
        r = json.loads(js.read_text())
        gain = 100 * (1 - r["refine_1024"]["l1_m"] / r["init_1024"]["l1_m"])
        gain3 = 100 * (1 - r["refine_1024"]["chamfer_m2"] / r["init_1024"]["chamfer_m2"])
        noise = f.name.rsplit("-", 1)[1]
        results.setdefault(key, {"noisy": [], "noisy3": [], "clean": []})
        name = f"{f.name} {n} pts sigma {sigma}" + ("" if is_val else " (training)")
        results[key]["noisy" if noise != "none" else "clean"].append((gain, name))
        if noise != "none":
            results[key]["noisy3"].append((gain3, name))
    print("| anchor rel | radius (spacings) | frame ratio | worse rel | fill rel | worse gate | sigma excess | despike stretch | noisy validation mean l2 gain | noisy worst | noisy mean l3 gain | noiseless mean | noiseless worst |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    mean = lambda v: sum(g for g, _ in v) / max(len(v), 1)
    admissible = []
    for key, r in sorted(results.items()):
        mn, mc = mean(r["noisy"]), mean(r["clean"])
        wn, wc = min(r["noisy"]), min(r["clean"])
        print("| " + " | ".join(f"{x:g}" for x in key) + f" | {mn:+.2f} % | {wn[0]:+.1f} % ({wn[1]}) | "
              f"{mean(r['noisy3']):+.1f} % | {mc:+.1f} % | {wc[0]:+.1f} % ({wc[1]}) |")
        if wc[0] >= -a.max_noiseless_loss:
            admissible.append((mn, wc[0], key, mean(r["noisy3"])))
    if not admissible:
        print(f"no setting keeps every noiseless flight within {a.max_noiseless_loss:g} % of init")
        return
    # The l2 gain is not bought with Chamfer: within --l3-tolerance of the best l3 gain.
    top3 = max(m3 for _, _, _, m3 in admissible)
    admissible = [x[:3] for x in admissible if x[3] >= top3 - a.l3_tolerance]
    # Do no harm first: among the admissible settings within --gain-tolerance points of the
    # best noisy gain, the one with the smallest noiseless loss (then the higher gain).
    top = max(mn for mn, _, _ in admissible)
    mn, wc, best = max((x for x in admissible if x[0] >= top - a.gain_tolerance),
                       key=lambda x: (round(x[1], 1), x[0]))
    print(f"chosen: anchor rel {best[0]:g}, radius {best[1]:g}, max_ratio {best[2]:g}, "
          f"worse_rel {best[3]:g}, fill_rel {best[4]:g}, worse_gate_rel {best[5]:g}, sigma_excess_max {best[6]:g}, "
          f"despike max_stretch {best[7]:g} "
          f"(noisy validation mean gain {mn:+.1f} %, best admissible {top:+.1f} %; noiseless worst {wc:+.1f} %)")
    print("set them in RefineGuard::default (services/geometry/src/guard.rs)")

if __name__ == "__main__":
    main()
