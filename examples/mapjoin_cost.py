"""Filter cost of map joining at 1000 and 5000 features (synthetic corridor).

The feature-level corridor of ``mapjoin_figures.py`` (corners every 0.5 m on both walls,
observed within 3 m with Gaussian noise, oracle association inside a local map, JCBB in
the joins), run with the full EKF, with sequential and divide-and-conquer joining into one
map, and with joined maps bounded to ``--max-features`` (``MapJoiner(max_features=...)``:
a chain of joined maps, O(n · max_features) memory). Per run: CPU per step amortised over
the run (predictions, updates, augmentations, joins and the final joins), the largest
covariance held (MB), the features of the final map(s) and the average per-feature NEES
of the final map against the truth (3 when consistent). A run whose joined covariance
would exceed ``--max-mb`` is not made.

    python examples/mapjoin_cost.py [--features 1000,5000] [--p 40] [--max-features 400]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mapjoin_figures import OBS_STD, ODO_STD, synthetic_corridor  # noqa: E402

from vorslam.ekf import EKF  # noqa: E402
from vorslam.geometry import relative, wrap_angle  # noqa: E402
from vorslam.mapjoin import MapJoiner, start_local_map  # noqa: E402


def run(corners, poses, increments, p: int, order: str, max_features: int,
        rng: np.random.Generator) -> dict:
    """One run; see the module docstring for what is measured."""
    q = np.diag(ODO_STD**2)
    r = np.diag(OBS_STD**2)
    ekf = EKF(poses[0], np.zeros((3, 3)))
    joiner = MapJoiner(order, max_features=max_features) if p else None
    label_to_id: dict[int, int] = {}
    label_of: dict[int, int] = {}
    largest = 0
    false_pairs = 0
    start = time.process_time()
    for k in range(len(poses)):
        z_true = relative(poses[k], corners)
        seen = np.flatnonzero(np.hypot(z_true[:, 0], z_true[:, 1]) < 3.0)
        z = z_true[seen] + rng.standard_normal((len(seen), 3)) * OBS_STD
        if k:
            ekf.predict(increments[k - 1], q)
        if joiner is not None and ekf.num_features >= p:
            for dup, survivor in joiner.add(ekf).items():
                false_pairs += label_of.get(dup, -1) != label_of.get(survivor, -1)
                label_of.setdefault(survivor, label_of.get(dup, -1))
            largest = max(largest, max(m.num_features for m in joiner.maps))
            ekf = start_local_map(first_id=joiner.next_id)
            label_to_id = {}
        known = [j for j, lab in enumerate(seen) if lab in label_to_id]
        if known:
            ekf.update(np.array([label_to_id[seen[j]] for j in known]), z[known],
                       np.repeat(r[None], len(known), axis=0))
        for j, lab in enumerate(seen):
            if lab not in label_to_id:
                label_to_id[int(lab)] = fid = ekf.augment(z[j], r)
                label_of[fid] = int(lab)
    if joiner is not None:
        moved = joiner.add(ekf)
        moved.update(joiner.collapse())
        false_pairs += sum(label_of.get(d, -1) != label_of.get(v, -1) for d, v in moved.items())
        ids, feats, covs = joiner.world_features()
        largest = max(largest, max(m.num_features for m in joiner.maps))
    else:
        ids, feats, covs = ekf.ids, ekf.features(), ekf.feature_covariances()
        largest = ekf.num_features
    cpu = time.process_time() - start
    labels = np.array([label_of[int(i)] for i in ids])
    err = feats - corners[labels]
    err[:, 2] = wrap_angle(err[:, 2])
    nees = np.einsum("ni,ni->n", err, np.linalg.solve(covs, err[..., None])[..., 0])
    sizes = [len(ids)] if joiner is None else [m.num_features for m in joiner.maps]
    bounds = np.cumsum([0] + sizes)
    return {"ms": 1e3 * cpu / len(poses), "mb": (3 + 3 * largest) ** 2 * 8 / 1e6,
            "features": len(ids), "maps": len(sizes), "nees": float(nees.mean()),
            "false_pairs": int(false_pairs),
            "nees_by_map": [float(nees[a:b].mean()) for a, b in zip(bounds[:-1], bounds[1:],
                                                                    strict=True)]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--features", default="1000,5000")
    parser.add_argument("--p", type=int, default=40, help="local map size (features)")
    parser.add_argument("--max-features", type=int, default=400,
                        help="bound of a joined map in the bounded runs")
    parser.add_argument("--max-mb", type=float, default=300.0,
                        help="skip runs whose largest covariance would exceed this")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    for n in (int(v) for v in args.features.split(",")):
        corners, poses, increments = synthetic_corridor(n, np.random.default_rng(args.seed))
        runs = [("full EKF", 0, "sequential", 0), ("sequential", args.p, "sequential", 0),
                ("tree", args.p, "tree", 0),
                (f"bounded {args.max_features}", args.p, "sequential", args.max_features)]
        for name, p, order, bound in runs:
            dense = (3 + 3 * (bound or n)) ** 2 * 8 / 1e6
            if dense > args.max_mb or (p == 0 and n > 2000):
                print(f"{n} features  {name:12s}  not run: a {dense:.0f} MB covariance", flush=True)
                continue
            row = run(corners, poses, increments, p, order, bound,
                      np.random.default_rng(args.seed + 1))
            print(f"{n} features  {name:12s}  p={p:3d}  {row['ms']:6.3f} ms/step  "
                  f"largest P {row['mb']:7.1f} MB  {row['features']} features in "
                  f"{row['maps']} map(s)  feature NEES {row['nees']:.2f}", flush=True)


if __name__ == "__main__":
    main()
