"""Retrieval alone as the map grows: how often a query's place is among the keyframes the
descriptor ranks first, per descriptor and whitening, on ``bench_scale.py``'s procedural city.

For every keyframe of the city's largest map (run ``bench_scale.py`` first: it renders the city
and its maps under ``--cache``) and every query, one pass of the network gives both descriptors:
``global`` (the network's GeM of the frozen conv5, the reference's) and ``regions`` (the GeM of
the hypercolumn over the image's quarters, ``models.retrieval.regional_descriptor``, ours). Each
is ranked by dot product over the first N keyframes (N in ``--sizes``), without whitening and
with the PCA whitening learned on those N keyframes (``models.fit_pca_whitening``, shrinkage 0 and
``--shrinkage``). Then the localizer's default, ``regions`` with that PCA and its first
``--shortlist`` keyframes re-ranked by the local score (``localization.retrieval``: the
``ShortlistIndex`` of the largest map's database, which ``bench_scale.py`` builds), against the
same re-ranking by the count of mutual nearest neighbours between the same rows and cells. A
query's place is found at k when one of its k first keyframes lies within 10 m of it
(``bench_scale.FAR``). Printed: that share at k = 1, 5 (``num_candidates``) and 20, for all
queries, day and night.

    python benchmarks/bench_retrieval.py [--sizes 100,1000,5000] [--queries 60] [--shrinkage 0.3]
        [--shortlist 50]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


@torch.no_grad()
def descriptors(net, paths: list[Path], label: str, hypercolumns: bool = False) -> dict:
    """``{"global": (n, D), "regions": (n, 4 C)}`` of the images at ``paths``, one pass each,
    with ``"hypercolumn": (n, C, h, w)`` float16 when ``hypercolumns``."""
    from dran_lightning.io.images import read_image
    from dran_lightning.models.retrieval import regional_descriptor

    out: dict[str, list[torch.Tensor]] = {"global": [], "regions": [], "hypercolumn": []}
    tic = time.perf_counter()
    for i, path in enumerate(paths):
        image = torch.from_numpy(read_image(path)).permute(2, 0, 1)[None]
        result = net(image.contiguous(memory_format=torch.channels_last),
                     outputs=("global", "hypercolumn"))  # fmt: skip
        out["global"].append(result.global_descriptor[0])
        out["regions"].append(regional_descriptor(result.hypercolumn)[0])
        if hypercolumns:
            out["hypercolumn"].append(result.hypercolumn[0].half())
        if (i + 1) % 500 == 0:
            print(f"{label}: {i + 1} / {len(paths)} in {time.perf_counter() - tic:.0f} s",
                  flush=True)  # fmt: skip
    stacked = {k: torch.stack(v) for k, v in out.items() if v}
    return {k: v if k == "hypercolumn" else v.double() for k, v in stacked.items()}


def mutual_neighbours(points: torch.Tensor, cells: torch.Tensor) -> float:
    """The pairs of ``points (P, d)`` and ``cells (M, d)`` that are each other's nearest by
    cosine (both L2-normalised): the score the local one is compared with."""
    similarity = points @ cells.T
    nearest_point = similarity.argmax(dim=0)
    return float((nearest_point[similarity.argmax(dim=1)] == torch.arange(len(points))).sum())


def reranked(scores: np.ndarray, index, hypercolumns: torch.Tensor, k: int, score) -> np.ndarray:
    """``(Q, M)`` keyframe orders: by ``scores``, the first ``k`` of each query re-ranked by
    ``score(points, cells)`` over the rows of ``index`` (a ``ShortlistIndex``) as the localizer
    orders them (``retrieval.fused_order``: descriptor rank plus score rank)."""
    from dran_lightning.localization.retrieval import fused_order

    order = np.argsort(-scores, axis=1, kind="stable")
    for q in range(len(order)):
        head = order[q, :k].tolist()
        order[q, :k] = fused_order(head, index.scores(head, hypercolumns[q].float(), score))
    return order


def whitened_scores(x: torch.Tensor, q: torch.Tensor, shrinkage: float | None) -> np.ndarray:
    """``(Q, N)`` dot products of queries ``q`` and keyframes ``x``, whitened by the PCA of ``x``
    with ``shrinkage`` (None: not whitened)."""
    from dran_lightning.models import apply_whitening, fit_pca_whitening

    if shrinkage is not None:
        weight, bias = fit_pca_whitening(x, shrinkage=shrinkage)
        x, q = apply_whitening(x.float(), weight, bias), apply_whitening(q.float(), weight, bias)
    return (q @ x.T).double().numpy()


def found_at(order: np.ndarray, near: np.ndarray, ks: tuple[int, ...]) -> np.ndarray:
    """``(Q, len(ks))`` bool: a keyframe within reach among the ``k`` first of each query's
    ``order``."""
    hits = np.take_along_axis(near, order, axis=1)
    first = np.where(hits.any(axis=1), hits.argmax(axis=1), order.shape[1])
    return first[:, None] < np.array(ks)[None]


def main(argv: list[str] | None = None) -> int:
    from dran_lightning.io.lists import read_poses, read_query_list
    from dran_lightning.localization import Localizer
    from dran_lightning.localization.database import MapDatabase
    from dran_lightning.localization.options import AUTO_PCA_KEYFRAMES
    from dran_lightning.localization.retrieval import ShortlistIndex, best_similarity

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="100,1000,5000")
    parser.add_argument("--queries", type=int, default=60)
    parser.add_argument("--shrinkage", type=float, default=0.3)
    parser.add_argument("--shortlist", type=int, default=50, help="keyframes re-ranked")
    parser.add_argument("--cache", type=Path, default=ROOT / "outputs" / "bench_scale")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    import bench_scale as bench  # this script's folder, on sys.path when it runs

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
    queries = descriptors(net, [data["images"] / e.name for e in entries], "queries", True)
    built = Path(bench.database_path(args.cache, city, f"k{sizes[-1]}", {}))
    if not built.is_file():
        raise SystemExit(f"{built}: no database of {sizes[-1]} keyframes; run bench_scale.py first")
    index = ShortlistIndex.of(MapDatabase(built))
    ks = (1, 5, 20)
    distance = np.linalg.norm(np.array(query_centres)[:, None] - centres[None], axis=2)
    print(f"\n{bench.cpu_name()}; {len(entries)} queries ({int((~night).sum())} day, "
          f"{int(night.sum())} night); place found at k: a keyframe within {bench.FAR:g} m "
          "among the k first\n")  # fmt: skip
    print(f"{'keyframes':>9}  {'descriptor':28}  {'whitening':12}  " + "  ".join(
        f"{'@' + str(k) + ' all | day | night':>22}" for k in ks))  # fmt: skip

    def row(n: int, label: str, whitening: str, order: np.ndarray) -> None:
        found = found_at(order, distance[:, :n] < bench.FAR, ks)
        cells = [
            f"{100 * found[:, j].mean():5.1f} | {100 * found[~night, j].mean():5.1f} | "
            f"{100 * found[night, j].mean():5.1f}"
            for j in range(len(ks))
        ]
        print(f"{n:9d}  {label:28}  {whitening:12}  " + "  ".join(f"{c:>22}" for c in cells))

    for n in sizes:
        for kind in ("global", "regions"):
            x, q = db[kind][:n], queries[kind]
            for label, shrinkage in (("none", None), ("pca 0", 0.0),
                                     (f"pca {args.shrinkage:g}", args.shrinkage)):  # fmt: skip
                scores = whitened_scores(x, q, shrinkage)
                row(n, kind, label, np.argsort(-scores, axis=1, kind="stable"))
        # the localizer's default: regions, PCA from AUTO_PCA_KEYFRAMES keyframes, a shortlist
        shrinkage = args.shrinkage if n >= AUTO_PCA_KEYFRAMES else None
        scores = whitened_scores(db["regions"][:n], queries["regions"], shrinkage)
        label = "none" if shrinkage is None else f"pca {shrinkage:g}"
        for name, score in (
            ("local score", best_similarity),
            ("mutual neighbours", mutual_neighbours),
        ):
            order = reranked(scores, index, queries["hypercolumn"], args.shortlist, score)
            row(n, f"+ {args.shortlist} by {name}", label, order)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
