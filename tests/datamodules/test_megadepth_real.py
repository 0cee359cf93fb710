"""MegaDepth preprocessing and pairs on real photographs: Strecha fountain-P11 (LIDAR-based GT
poses) with a COLMAP model triangulated by pycolmap from SIFT matches at the GT poses."""

from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from dran_lightning.datamodules import MegaDepthDataModule, preprocess_megadepth
from dran_lightning.datamodules.scene_info import load_scene_info

from .consistency import photometric_errors

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "strecha_fountain_p11"
SCALE = 1 / 6  # 3072x2048 -> 512x341


def _gt_rows():
    lines = (DATA / "gt_cameras_colmap.txt").read_text().splitlines()
    return [line.split() for line in lines if line and not line.startswith("#")][3:7]


def _triangulate(scene: Path, rows) -> None:
    images, db = scene / "images", scene / "features.db"
    fx, fy, cx, cy = (float(v) * SCALE for v in rows[0][3:7])
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model, reader.camera_params = "PINHOLE", f"{fx},{fy},{cx},{cy}"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.sift.max_num_features = 1500
    pycolmap.extract_features(
        db,
        images,
        image_names=[r[0] for r in rows],
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    database = pycolmap.Database.open(str(db))
    rec = pycolmap.Reconstruction()
    for camera in database.read_all_cameras():
        rec.add_camera_with_trivial_rig(camera)
    poses = {r[0]: [float(v) for v in r[7:]] for r in rows}
    for im in database.read_all_images():  # GT poses with the database's ids and keypoints
        keypoints = database.read_keypoints(im.image_id)[:, :2].astype(np.float64)
        qw, qx, qy, qz, *t = poses[im.name]
        rec.add_image_with_trivial_frame(
            pycolmap.Image(
                name=im.name, keypoints=keypoints, camera_id=im.camera_id, image_id=im.image_id
            ),
            pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([qx, qy, qz, qw])), np.array(t)),
        )
    database.close()
    (scene / "sparse").mkdir()
    pycolmap.triangulate_points(rec, db, images, scene / "sparse")
    db.unlink()


@pytest.fixture(scope="module")
def fountain(tmp_path_factory):
    if not (DATA / "gt_cameras_colmap.txt").is_file():
        pytest.skip(f"real data not found: {DATA}")
    root = tmp_path_factory.mktemp("megadepth_real")
    scene = root / "Undistorted_SfM" / "fountain"
    rows = _gt_rows()
    for row in rows:
        image = cv2.imread(str(DATA / "images" / row[0]))
        small = cv2.resize(image, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_AREA)
        (scene / "images").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(scene / "images" / row[0]), small)
    _triangulate(scene, rows)
    preprocess_megadepth(root, min_image_side=256)
    return root


def test_real_pairs_land_on_the_same_content(fountain):
    info = load_scene_info(fountain / "scene_info" / "fountain.npz")
    assert info["rotations"].tolist() == [0, 0, 0, 0] and len(info["points3D"]) > 300
    dm = MegaDepthDataModule(
        root=str(fountain),
        train_scenes=("fountain",),
        val_scenes=("fountain",),
        batch_size=2,
        num_workers=2,
        resize=160,
        crop=160,
        max_num_points3D=128,
        min_overlap=0.1,
    )
    dm.setup("fit")
    ratios = []
    for batch in dm.train_dataloader():
        for b in range(len(batch["scene"])):
            err, shuffled, n = photometric_errors(batch, b)
            if n >= 16:
                ratios.append(err / shuffled)
    # pycolmap's multi-threaded SIFT and triangulation give other points from run to run: a
    # pair's ratio has been seen from 0.09 to 0.56, a shuffled (unrelated) pair's is about 1
    assert len(ratios) >= 3 and np.mean(ratios) < 0.35 and max(ratios) < 0.7, ratios
