"""Frame measurement of docs/ACCURACY.md "Frames": detect() on the tuning scenes moved by a
random rigid transform (MODE: trans, trans-voxel, trans-12mm, trans-novox, rot, rot-novox,
perm), detections mapped back and compared.  python scripts/frames.py rot"""
import sys, numpy as np, time
from fruitcluster import detect, evaluate
from fruitcluster.validation import cached_scene, select, score_scene, Tally
from fruitcluster.scenes._row import transform_scene

def rand_rot(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0: q[:, 0] = -q[:, 0]
    return q

def match(a, b):
    """per centre of a, distance to nearest of b"""
    if len(a) == 0 or len(b) == 0: return np.full(len(a), np.inf)
    d = np.linalg.norm(a[:, None] - b[None], axis=2)
    return d.min(1)

mode = sys.argv[1]   # rot | trans | rot-novox
kw = {'voxel_size': None} if mode.endswith('novox') else {}
pairs = select('tuning')
rng = np.random.default_rng(13)
base = Tally(); moved = Tally()
dcount = []; dists = []
for fam, seed in pairs:
    s = cached_scene(fam, seed)
    d0 = detect(s.xyz, s.rgb, **kw)
    base.add(score_scene(s, d0.centers))
    t = np.eye(4)
    if mode.startswith('rot'):
        t[:3, :3] = rand_rot(rng)
    t[:3, 3] = rng.uniform(-50, 50, 3)
    if mode == 'trans-voxel':  # a multiple of the 4 mm voxel
        t[:3, 3] = np.round(t[:3, 3] / 0.004) * 0.004
    if mode == 'trans-12mm':  # a multiple of the voxel and of the refinement's 12 mm cells
        t[:3, 3] = np.round(t[:3, 3] / 0.012) * 0.012
    if mode == 'perm':  # z up -> z as depth: a quarter turn about x, cells onto cells
        t[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
        t[:3, 3] = np.round(t[:3, 3] / 0.012) * 0.012
    s2 = transform_scene(s, t, 'test')
    d1 = detect(s2.xyz, s2.rgb, **kw)
    moved.add(score_scene(s2, d1.centers))
    back = (d1.centers - t[:3, 3]) @ t[:3, :3]   # inverse of x' = R x + t
    dcount.append(len(d1) - len(d0))
    dists.extend(match(d0.centers, back).tolist())
dists = np.array(dists)
b, m = base.row(), moved.row()
print(f"{mode}: {len(pairs)} scenes; base TP/FP/FN {base.tp}/{base.fp}/{base.fn} TPR {100*b['tpr']:.1f} FPR {100*b['fpr']:.1f}"
      f" | moved TP/FP/FN {moved.tp}/{moved.fp}/{moved.fn} TPR {100*m['tpr']:.1f} FPR {100*m['fpr']:.1f}")
dc = np.array(dcount)
print(f"  count change per scene: scenes changed {np.count_nonzero(dc)}, sum |dK| {np.abs(dc).sum()}, net {dc.sum()}")
fin = np.isfinite(dists)
print(f"  centre moved (mapped back, to nearest): median {1e3*np.median(dists[fin]):.3g} mm, p90 {1e3*np.quantile(dists[fin],0.9):.3g} mm,"
      f" within 1 um {np.mean(dists<1e-6)*100:.1f} %, within 1 mm {np.mean(dists<1e-3)*100:.1f} %, max(finite) {1e3*dists[fin].max():.3g} mm")
