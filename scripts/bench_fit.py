"""Per-fit time of fruitcluster.refine.fit_ellipsoid on generated fruit caps (bent, tapered, half
seen, noisy); with any argument also refine time at 1e6 points (/tmp/acc_scene1e6.npz) per model.

    python scripts/bench_fit.py [1e6]
"""
import sys, time
import numpy as np
import fruitcluster as fc
from fruitcluster.refine import fit_ellipsoid

def body(rng, n=600):
    L = rng.uniform(0.07, 0.22); W = rng.uniform(0.045, 0.09)
    if L < W: L, W = W, L
    tau = rng.uniform(0.1, 0.95); kappa = rng.uniform(0, 0.4) * (rng.random() < 0.5)
    s = rng.uniform(-1, 1, n); phi = rng.uniform(0, 2*np.pi, n)
    g = np.sqrt(np.clip(1 - s**2, 0, 1)) * (tau + (1 - tau) * (1 + s) / 2)
    g /= g.max()
    R = W / 2 * g
    p = np.stack([-kappa * L * s**2 / 4 + R*np.cos(phi), R*np.sin(phi), s*L/2], 1)
    # seen from one side (half), noise
    p = p[p[:, 0] + 0.3 * rng.standard_normal(n) * 0.01 < 0.5 * np.abs(p[:, 0]).max()]
    p += rng.normal(0, 0.0015, p.shape)
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    return p @ q.T + rng.uniform(-1, 1, 3)

rng = np.random.default_rng(5)
clouds = [body(rng) for _ in range(200)]
for rep in range(2):
    t = time.perf_counter()
    for c in clouds:
        fit_ellipsoid(c, iterations=15, max_points=300)
    dt = time.perf_counter() - t
print(f"fit_ellipsoid: {dt / len(clouds) * 1e3:.3f} ms per fit ({len(clouds)} caps, ~{np.mean([len(c) for c in clouds]):.0f} points)")
if len(sys.argv) > 1:
    d = np.load("/tmp/acc_scene1e6.npz")
    x, c = d["xyz"], d["rgb"]
    for model in ("sphere", "ellipsoid"):
        ts = []
        for _ in range(3):
            ts.append(fc.detect(x, c, fruit_model=model).timings["refine"])
        print(f"refine at 1e6 ({model}): min {min(ts):.3f} s of {ts}")
