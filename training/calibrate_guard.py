"""Calibrates the refinement guard (services/geometry/src/guard.rs) on the validation
flights, never on the test flights.

    python3 training/calibrate_guard.py [--data training/data] [--out training/runs/guard]

Evaluates every validation flight (`training/data/flights/{plazanueva,procedural-21}-*`,
random poses over 25-200 m and 0-25 degrees, all noise models, with and without sigmas)
through the workers' pipeline (`terrainmesh eval --methods init,refine,refine_raw`), then
replays the guard's rule `refined_median_rel <= ratio * init_median_rel + slack` offline
on the per-frame keypoint fits for a grid of (ratio, slack), and prints the mean l2 gain
over the noisy flights and the worst noiseless flight for each. The chosen pair is the
one with the best noisy gain whose every noiseless flight stays within 2 % of init
(margin for the 5 % of the test target). Needs only the standard library.
"""

import argparse
import itertools
import json
import pathlib
import subprocess


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--data", default="training/data")
    p.add_argument("--out", default="training/runs/guard")
    p.add_argument("--model", default=None)
    p.add_argument("--max-frames", type=int, default=30, help="frames per validation flight")
    a = p.parse_args()
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    flights = sorted(
        f for f in pathlib.Path(a.data, "flights").iterdir()
        if f.name.startswith(("plazanueva-", "procedural-21-"))
    )
    runs = []
    for f in flights:
        counts = sorted(int(d.name.split("_")[1]) for d in f.glob("Pcds_*"))
        for sigma in ("none", "given"):
            for n in counts:
                js = out / f"{f.name}-{n}-{sigma}.json"
                if not js.exists():
                    cmd = ["target/release/terrainmesh", "eval", "--dataset", str(f), "--methods",
                           "init,refine,refine_raw", "--points", str(n), "--sigma", sigma,
                           "--max-frames", str(a.max_frames), "--json", str(js)]
                    if a.model:
                        cmd += ["--model", a.model]
                    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
                r = json.loads(js.read_text())
                noise = f.name.rsplit("-", 1)[1]
                runs.append((f"{f.name} {n} pts sigma {sigma}", noise, r["per_frame"]))
    ratios = [0.8, 0.9, 1.0, 1.1, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0, 1e9]
    slacks = [0.0, 0.001, 0.002, 0.004]
    sigma_factors = [0.0, 0.5, 1.0, 2.0]

    def replay(ratio, slack, sf):
        noisy, clean = [], []
        for name, noise, frames in runs:
            init = sum(fr["init_1024"]["l1_m"] for fr in frames)
            chosen = 0.0
            for fr in frames:
                g = fr["refine_1024"]["guard"]
                ok = g["refined_median_rel"] <= ratio * g["init_median_rel"] + slack
                s = g.get("sigma_median_rel")
                ok = ok or (s is not None and sf > 0 and g["refined_median_rel"] <= sf * s)
                chosen += fr["refine_raw_1024"]["l1_m"] if ok else fr["init_1024"]["l1_m"]
            gain = 100 * (1 - chosen / init)
            (clean if noise == "none" else noisy).append((gain, name))
        return noisy, clean

    print("| ratio | slack | sigma factor | noisy mean gain l2 | noisy worst | noiseless mean | noiseless worst |")
    print("|---|---|---|---|---|---|---|")
    best = None
    for ratio, slack, sf in itertools.product(ratios, slacks, sigma_factors):
        noisy, clean = replay(ratio, slack, sf)
        mn = sum(g for g, _ in noisy) / len(noisy)
        mc = sum(g for g, _ in clean) / len(clean)
        wn, wc = min(noisy), min(clean)
        label = "off" if ratio > 1e8 else f"{ratio:g}"
        print(f"| {label} | {slack:g} | {sf:g} | {mn:+.1f} % | {wn[0]:+.1f} % ({wn[1]}) | {mc:+.1f} % | {wc[0]:+.1f} % ({wc[1]}) |")
        if wc[0] >= -2.0 and (best is None or mn > best[0]):
            best = (mn, ratio, slack, sf)
    if best:
        print(f"chosen: ratio {best[1]:g}, slack {best[2]:g}, sigma factor {best[3]:g} (noisy mean gain {best[0]:+.1f} %)")
    else:
        print("no setting keeps every noiseless validation flight within 2 % of init")


if __name__ == "__main__":
    main()
