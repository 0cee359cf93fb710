import pytest
import torch

from dran_lightning.io.colmap import read_model
from tests.localization.helpers import StubDRAN, make_reconstruction, write_images


@pytest.fixture(autouse=True)
def cache_home(tmp_path, monkeypatch):
    """Default map databases (``MapDatabase.default_path``) go under the test's folder."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.fixture
def small_map(tmp_path):
    """A 4-keyframe COLMAP model (320x240 PINHOLE) with smooth random images."""
    sfm, _, _ = make_reconstruction(tmp_path, num_images=4, num_points=300, size=(320, 240))
    model = read_model(sfm)
    images = tmp_path / "images"
    write_images(images, list(model.image_names), (320, 240))
    return sfm, images, model


@pytest.fixture
def stub_model():
    torch.manual_seed(0)
    return StubDRAN()
