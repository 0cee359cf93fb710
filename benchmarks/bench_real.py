"""Localization on posed real image sets of ../shared/data, beside a classical SIFT + PnP baseline.

For each set (``gt_cameras_colmap.txt``: ``name w h fx fy cx cy qw qx qy qz tx ty tz``,
world-to-camera, PINHOLE): images are resized to a longer side of at most ``--max-size``, every
``--every``-th image is held out as a query, and the map is built from the ground-truth poses of
the others (``dran_lightning.mapping``, the builder of ``dran map --poses``): SIFT (pycolmap) on
all images, exhaustive matching with geometric verification, and ``pycolmap.triangulate_points``
with the database images only. Then

- ours: ``Localizer`` (map database, retrieval, sparse-to-dense + PnP, LM) on that map;
- baseline: the verified SIFT matches of the query with every database image, lifted to the
  triangulated 3D points, ``pycolmap.estimate_and_refine_absolute_pose`` (4 px at 1024 px).

Errors are reported in metres and degrees; recall thresholds are scaled to the scene (fractions
of the median distance of the database cameras to their centroid). Usage::

    python benchmarks/bench_real.py [--checkpoint CKPT] [--sets temple tum ...] [--quick]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data"
SETS = {
    "temple": "middlebury_temple_ring",
    "fountain": "strecha_fountain_p11",
    "herzjesu": "strecha_herzjesu_p8",
    "tum": "tum_fr3_long_office",
    "kitti": "kitti06_frames",
}
FRACTIONS = ((0.01, 2.0), (0.025, 5.0), (0.1, 10.0))


def read_gt(folder: Path) -> list[dict]:
    rows = []
    for line in (folder / "gt_cameras_colmap.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            t = line.split()
            path = next(folder.rglob(t[0]))
            rows.append(
                {
                    "name": t[0],
                    "path": path,
                    "size": (int(t[1]), int(t[2])),
                    "K": np.array(t[3:7], float),
                    "q": np.array(t[7:11], float),
                    "t": np.array(t[11:14], float),
                }
            )
    return rows


def prepare(rows: list[dict], out: Path, max_size: int) -> None:
    """Resized RGB copies (PNG) and scaled COLMAP intrinsics (c scales with the image)."""
    from dran_lightning.io.images import read_image, resize_image, write_image

    for r in rows:
        image = read_image(r["path"])
        h, w = image.shape[:2]
        s = min(1.0, max_size / max(w, h))
        if s < 1:
            image = resize_image(image, size=(round(w * s), round(h * s)))
        nh, nw = image.shape[:2]
        r["K"] = r["K"] * np.array([nw / w, nh / h, nw / w, nh / h])
        r["size"] = (nw, nh)
        write_image(out / r["name"].replace(".jpg", ".png"), image)
        r["name"] = r["name"].replace(".jpg", ".png")


def camera_entries(rows: list[dict]) -> dict:
    """Per image name its PINHOLE intrinsics as a query-list entry."""
    from dran_lightning.io.lists import QueryEntry

    return {r["name"]: QueryEntry(r["name"], "PINHOLE", *r["size"], tuple(r["K"])) for r in rows}


def build_map(rows, db_rows, work: Path):
    """SIFT + exhaustive matching of all images; triangulation from the GT poses of db_rows
    (``dran_lightning.mapping``, as ``dran map --poses``)."""
    import pycolmap

    from dran_lightning import mapping

    database = work / "sift.db"
    names = [r["name"] for r in rows]
    mapping.extract_and_match(database, work / "images", names, camera_entries(rows))
    (work / "sfm").mkdir(exist_ok=True)
    poses = {r["name"]: (r["q"], r["t"]) for r in db_rows}
    tri = mapping.triangulate_known_poses(database, work / "images", work / "sfm", poses)
    db = pycolmap.Database.open(str(database))
    ids = {im.name: im.image_id for im in db.read_all_images()}
    return db, ids, tri


def baseline(db, ids, tri, query, db_rows, camera) -> tuple[np.ndarray, np.ndarray] | None:
    """Classical: verified SIFT matches to every db image -> 2D-3D -> PnP (None if it fails)."""
    import pycolmap

    q_id = ids[query["name"]]
    q_kps = db.read_keypoints(q_id)[:, :2]
    p2d, p3d = [], []
    for r in db_rows:
        image = tri.image(ids[r["name"]])
        try:
            matches = db.read_two_view_geometry(q_id, image.image_id).inlier_matches
        except (ValueError, RuntimeError):
            continue
        for a, b in np.asarray(matches).reshape(-1, 2):
            point = image.points2D[int(b)]
            if point.has_point3D():
                p2d.append(q_kps[a])
                p3d.append(tri.points3D[point.point3D_id].xyz)
    if len(p2d) < 12:
        return None
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = 4.0 * max(query["size"]) / 1024
    ret = pycolmap.estimate_and_refine_absolute_pose(np.array(p2d), np.array(p3d), camera, options)
    if ret is None or ret["num_inliers"] < 12:
        return None
    cfw = ret["cam_from_world"]
    x, y, z, w = cfw.rotation.quat
    return np.array([w, x, y, z]), np.asarray(cfw.translation)


def evaluate_set(key, args, localizer_factory) -> None:
    import pycolmap

    from dran_lightning.io.lists import write_query_list
    from dran_lightning.localization import evaluate_poses

    rows = read_gt(DATA / SETS[key])
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        prepare(rows, work / "images", args.max_size)
        queries = rows[args.every // 2 :: args.every]
        db_rows = [r for r in rows if r not in queries]
        tic = time.perf_counter()
        db, ids, tri = build_map(rows, db_rows, work)
        t_map = time.perf_counter() - tic
        cameras = camera_entries(queries)
        entries = [cameras[r["name"]] for r in queries]
        write_query_list(work / "queries.txt", entries)
        gt = {r["name"]: (r["q"], r["t"]) for r in queries}
        centres = np.stack([-Pose_R(r["q"]).T @ r["t"] for r in db_rows])
        scale = float(np.median(np.linalg.norm(centres - centres.mean(0), axis=1)))
        thresholds = [(f * scale, deg) for f, deg in FRACTIONS]

        loc = localizer_factory()
        tic = time.perf_counter()
        loc.load_map(work / "sfm", work / "images", work / "db.h5", progress=False)
        t_db = time.perf_counter() - tic
        tic = time.perf_counter()
        results = loc.localize_list(entries, work / "images")
        t_ours = (time.perf_counter() - tic) / len(entries)
        ours = {
            r.name: tuple(x.numpy() for x in r.q_from_world.to_colmap())
            for r in results
            if r.q_from_world is not None
        }
        tic = time.perf_counter()
        camera = pycolmap.Camera(
            model="PINHOLE",
            width=queries[0]["size"][0],
            height=queries[0]["size"][1],
            params=list(queries[0]["K"]),
        )
        base = {q["name"]: p for q in queries if (p := baseline(db, ids, tri, q, db_rows, camera))}
        t_base = (time.perf_counter() - tic) / len(entries)
        print(
            f"\n== {SETS[key]}: {len(db_rows)} db / {len(queries)} queries at {rows[0]['size'][0]}x"
            f"{rows[0]['size'][1]}, {tri.num_points3D()} points; scene scale {scale:.3f} m; "
            f"SIFT map {t_map:.1f} s, our database {t_db:.1f} s"
        )
        statuses = ", ".join(
            f"{s} {sum(r.status == s for r in results)}"
            for s in ("refined", "pnp_only", "retrieval_only", "failed")
        )
        for title, est, t in (
            ("DRAN (ours) " + statuses, ours, t_ours),
            ("SIFT + PnP (exhaustive, verified)", base, t_base),
        ):
            print(evaluate_poses(gt, est, thresholds).format(f"-- {title}: {t:.2f} s/query"))


def Pose_R(q: np.ndarray) -> np.ndarray:
    from dran_lightning.localization.evaluation import rotation_matrices

    return rotation_matrices(q[None])[0]


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--checkpoint", default=None, help="default: the embedded weights")
    p.add_argument(
        "--sets", nargs="+", choices=sorted(SETS), default=["temple", "fountain", "herzjesu", "tum"]
    )
    p.add_argument("--every", type=int, default=4, help="hold out every k-th image as a query")
    p.add_argument("--max-size", type=int, default=1024, help="longer image side")
    p.add_argument("--quick", action="store_true", help="temple ring at 640 px only")
    p.add_argument("--lm-iters", type=int, default=100)
    p.add_argument("--lm-damping", type=float, default=None, help="fixed LM damping")
    args = p.parse_args()
    if not DATA.is_dir():
        print(f"no data at {DATA}: nothing to do")
        return
    if args.quick:
        args.sets = ["temple"]
    from dran_lightning.localization import Localizer

    def factory():
        return Localizer.from_checkpoint(
            args.checkpoint, lm_iters=args.lm_iters, lm_damping=args.lm_damping
        )

    print(
        f"bench_real: checkpoint {args.checkpoint or 'embedded'}; recall thresholds = "
        f"{', '.join(f'{f:g} x scale, {d:g} deg' for f, d in FRACTIONS)}"
    )
    for key in args.sets:
        evaluate_set(key, args, factory)


if __name__ == "__main__":
    main()
