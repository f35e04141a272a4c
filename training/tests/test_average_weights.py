"""average_weights.py on the committed model: alpha 0 is the parent's weights, alpha 1 the
fine-tuned checkpoint's, alpha 0.25 the straight line between them, integer buffers
(the neighbour table) untouched; and a checkpoint trained from scratch or of another
layout is refused.

    training/.venv/bin/python training/tests/test_average_weights.py [MODEL.onnx]
"""

import subprocess
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from terrainmesh_train.warm_start import refine_net_from_onnx  # noqa: E402


def run(*args):
    return subprocess.run([sys.executable, str(ROOT / "average_weights.py"), *args],
                          capture_output=True, text=True)


def main():
    parent = sys.argv[1] if len(sys.argv) > 1 else "services/refine/model/terrainmesh-refine.onnx"
    net, _ = refine_net_from_onnx(parent)
    base = net.state_dict()
    gen = torch.Generator().manual_seed(0)
    tuned = {k: v + 0.01 * torch.randn(v.shape, generator=gen) if v.is_floating_point() else v.clone()
             for k, v in base.items()}
    with tempfile.TemporaryDirectory() as tmp:
        ck_path = Path(tmp) / "tuned.pt"
        torch.save({"model": tuned, "warm_start": "test parent"}, ck_path)
        for alpha in (0.0, 1.0, 0.25):
            out = Path(tmp) / f"avg-{alpha}.pt"
            r = run("--parent", parent, "--checkpoint", str(ck_path), "--alpha", str(alpha), "--out", str(out))
            assert r.returncode == 0, r.stderr
            got = torch.load(out, weights_only=False)
            assert got["averaged"]["alpha"] == alpha
            worst = 0.0
            for k, v in got["model"].items():
                if not v.is_floating_point():
                    assert torch.equal(v, tuned[k]), k
                    continue
                want = (1 - alpha) * base[k] + alpha * tuned[k]
                worst = max(worst, float((v - want).abs().max()))
            assert worst < 1e-6, f"alpha {alpha}: off by {worst}"
            print(f"alpha {alpha}: every tensor on the line, max |difference| {worst:.1e}")
        scratch = Path(tmp) / "scratch.pt"
        torch.save({"model": tuned, "warm_start": None}, scratch)
        r = run("--parent", parent, "--checkpoint", str(scratch), "--alpha", "0.5", "--out", str(Path(tmp) / "x.pt"))
        assert r.returncode != 0 and "trained from scratch" in r.stderr, r.stderr
        other = dict(tuned)
        other.pop(next(iter(other)))
        bad = Path(tmp) / "other.pt"
        torch.save({"model": other, "warm_start": "test parent"}, bad)
        r = run("--parent", parent, "--checkpoint", str(bad), "--alpha", "0.5", "--out", str(Path(tmp) / "y.pt"))
        assert r.returncode != 0 and "the networks differ" in r.stderr, r.stderr
        r = run("--parent", parent, "--checkpoint", str(ck_path), "--alpha", "1.5", "--out", str(Path(tmp) / "z.pt"))
        assert r.returncode != 0 and "must be within" in r.stderr, r.stderr
    print("ok")


if __name__ == "__main__":
    main()
