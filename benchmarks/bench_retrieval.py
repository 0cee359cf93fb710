"""Retrieval alone as the map grows: how often a query's place is among the keyframes the
descriptor ranks first, per descriptor and whitening, on ``bench_scale.py``'s procedural city.

For every keyframe of the city's largest map (run ``bench_scale.py`` first: it renders the city
and its maps under ``--cache``) and every query, one pass of the network gives both descriptors:
``global`` (the network's GeM of the frozen conv5, the reference's) and ``regions`` (the GeM of
the hypercolumn over the image's quarters, ``models.retrieval.regional_descriptor``, ours). Each
is ranked by dot product over the first N keyframes (N in ``--sizes``), without whitening and
with the PCA whitening learned on those N keyframes (``models.fit_pca_whitening``, shrinkage 0 and
``--shrinkage``). A query's place is found at k when one of its k first keyframes lies within
10 m of it (``bench_scale.FAR``). Printed: that share at k = 1, 5 (``num_candidates``) and 20, for
all queries, day and night.

    python benchmarks/bench_retrieval.py [--sizes 100,1000,5000] [--queries 60] [--shrinkage 0.3]
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _bench_scale():
    spec = importlib.util.spec_from_file_location("bench_scale", ROOT / "benchmarks/bench_scale.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@torch.no_grad()
def descriptors(net, paths: list[Path], label: str) -> dict[str, torch.Tensor]:
    """``{"global": (n, D), "regions": (n, 4 C)}`` of the images at ``paths``, one pass each."""
    from dran_lightning.io.images import read_image
    from dran_lightning.models.retrieval import regional_descriptor

    out: dict[str, list[torch.Tensor]] = {"global": [], "regions": []}
    tic = time.perf_counter()
    for i, path in enumerate(paths):
        image = torch.from_numpy(read_image(path)).permute(2, 0, 1)[None]
        result = net(image.contiguous(memory_format=torch.channels_last),
                     outputs=("global", "hypercolumn"))  # fmt: skip
        out["global"].append(result.global_descriptor[0])
        out["regions"].append(regional_descriptor(result.hypercolumn)[0])
        if (i + 1) % 500 == 0:
            print(f"{label}: {i + 1} / {len(paths)} in {time.perf_counter() - tic:.0f} s",
                  flush=True)  # fmt: skip
    return {k: torch.stack(v).double() for k, v in out.items()}


def found_at(scores: np.ndarray, near: np.ndarray, ks: tuple[int, ...]) -> np.ndarray:
    """``(Q, len(ks))`` bool: a keyframe within reach among the ``k`` best of each query."""
    order = np.argsort(-scores, axis=1, kind="stable")
    hits = np.take_along_axis(near, order, axis=1)
    first = np.where(hits.any(axis=1), hits.argmax(axis=1), scores.shape[1])
    return first[:, None] < np.array(ks)[None]


def main(argv: list[str] | None = None) -> int:
    from dran_lightning.io.lists import read_poses, read_query_list
    from dran_lightning.localization import Localizer
    from dran_lightning.models import apply_whitening, fit_pca_whitening

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="100,1000,5000")
    parser.add_argument("--queries", type=int, default=60)
    parser.add_argument("--shrinkage", type=float, default=0.3)
    parser.add_argument("--cache", type=Path, default=ROOT / "outputs" / "bench_scale")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    bench = _bench_scale()
    city = bench.City()
    sizes = sorted(int(s) for s in args.sizes.split(","))
    data = bench.generate(city, sizes, args.queries, args.cache)
    import pycolmap

    rec = pycolmap.Reconstruction(str(data["maps"][sizes[-1]]))
    ids = sorted(rec.images)
    centres = np.array([rec.images[i].projection_center() for i in ids])
    entries = read_query_list(data["queries"] / "queries_with_intrinsics.txt")
    gt = read_poses(data["queries"] / "gt_poses.txt")
    query_centres = []
    for entry in entries:
        qvec, tvec = gt[entry.name]
        R = pycolmap.Rotation3d(np.array([*qvec[1:], qvec[0]])).matrix()
        query_centres.append(-R.T @ np.asarray(tvec))
    night = np.array(["night" in e.name for e in entries])
    net = Localizer.from_checkpoint(None).model.extractor.eval()
    db = descriptors(net, [data["images"] / rec.images[i].name for i in ids], "keyframes")
    queries = descriptors(net, [data["images"] / e.name for e in entries], "queries")
    ks = (1, 5, 20)
    distance = np.linalg.norm(np.array(query_centres)[:, None] - centres[None], axis=2)
    print(f"\n{bench.cpu_name()}; {len(entries)} queries ({int((~night).sum())} day, "
          f"{int(night.sum())} night); place found at k: a keyframe within {bench.FAR:g} m "
          "among the k first\n")  # fmt: skip
    print(f"{'keyframes':>9}  {'descriptor':10}  {'whitening':12}  " + "  ".join(
        f"{'@' + str(k) + ' all | day | night':>22}" for k in ks))  # fmt: skip
    for n in sizes:
        near = distance[:, :n] < bench.FAR
        for kind in ("global", "regions"):
            x, q = db[kind][:n], queries[kind]
            for label, shrinkage in (("none", None), ("pca 0", 0.0),
                                     (f"pca {args.shrinkage:g}", args.shrinkage)):  # fmt: skip
                if shrinkage is None:
                    a, b = x, q
                else:
                    weight, bias = fit_pca_whitening(x, shrinkage=shrinkage)
                    a = apply_whitening(x.float(), weight, bias)
                    b = apply_whitening(q.float(), weight, bias)
                found = found_at((b @ a.T).double().numpy(), near, ks)
                cells = [
                    f"{100 * found[:, j].mean():5.1f} | {100 * found[~night, j].mean():5.1f} | "
                    f"{100 * found[night, j].mean():5.1f}"
                    for j in range(len(ks))
                ]
                print(f"{n:9d}  {kind:10}  {label:12}  " + "  ".join(f"{c:>22}" for c in cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
