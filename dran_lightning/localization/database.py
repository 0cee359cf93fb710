"""The map database: per keyframe of a COLMAP model, everything a query needs, computed once.

For every registered image ("keyframe") :meth:`MapDatabase.build` runs the network once and stores
its global descriptor and, for the 3D points it observes (track length >= ``min_track_length``,
3 as the reference), the hypercolumn samples used for sparse-to-dense matching and the alignment
features and confidences of the 3 levels used by the LM refinement (``features.sample_at_points``).
The cache file (``io.database_file``) is resumable, written atomically and fingerprinted: it is
rebuilt when the model files, the image files (size and mtime) or the options change, and rejected
(``ValueError``) when it was built with other network weights unless ``rebuild=True``.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
import torch
from tqdm import tqdm

from dran_lightning.geometry import Camera, Pose
from dran_lightning.io.colmap import model_files, read_model
from dran_lightning.io.database_file import (
    FORMAT_VERSION,
    DatabaseFile,
    DatabaseWriter,
    KeyframeRecord,
    file_signatures,
    read_fingerprint,
    state_dict_hash,
)
from dran_lightning.io.images import read_image

from .features import prepare_image, sample_at_points

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class DatabaseOptions:
    """How keyframes are processed (part of the cache fingerprint).

    Attributes:
        hypercolumn: "full" (2048 * width channels) or "light" (1280 * width).
        min_track_length: points seen by fewer images of the whole model are dropped.
        resize_max: longer image side before the network (None = native size).
        pad: border in pixels at every level inside which samples are invalid.
        half: store hypercolumns and features as float16 (half the disk and memory).
    """

    #: Fields a :class:`~dran_lightning.localization.Localizer` sets itself (the hypercolumn kind
    #: of its mode, the border pad of its checkpoint's LM): not options of a command.
    DERIVED: ClassVar[tuple[str, ...]] = ("hypercolumn", "pad")

    hypercolumn: Literal["full", "light"] = "full"
    min_track_length: int = 3
    resize_max: int | None = 1024
    pad: int = 2
    half: bool = False

    def __post_init__(self):
        if self.hypercolumn not in ("full", "light"):
            raise ValueError(f"hypercolumn must be 'full' or 'light', got {self.hypercolumn!r}")
        if self.min_track_length < 1 or self.pad < 0:
            raise ValueError(
                f"need min_track_length >= 1 and pad >= 0, got {self.min_track_length}, {self.pad}"
            )
        if self.resize_max is not None and self.resize_max < 16:
            raise ValueError(f"resize_max must be >= 16 or None, got {self.resize_max}")


@dataclass(frozen=True)
class Keyframe:
    """One keyframe's cached data as float32 tensors on the database device (N points)."""

    p3d: torch.Tensor  # (N, 3) float64 world coordinates
    hypercolumn: torch.Tensor  # (N, Ch)
    features: tuple[torch.Tensor, ...]  # per level (N, C_l), L2-normalised
    confidences: tuple[torch.Tensor, ...]  # per level (N,)


def fingerprint(
    sfm: Path, images: Path, names, net: torch.nn.Module, options, compute_dtype
) -> dict:
    """The inputs a database depends on (see the module docstring)."""
    return {
        "compute_dtype": str(compute_dtype or torch.float32),
        "format": FORMAT_VERSION,
        "model": file_signatures(sfm, [p.name for p in model_files(sfm)]),
        "images": file_signatures(images, list(names)),
        "weights": state_dict_hash(net.state_dict()),
        "options": asdict(options),
    }


class MapDatabase:
    """A built database, opened for queries.

    Attributes:
        names: keyframe image names (M,).
        cameras: :class:`Camera` (M,) of the keyframes at their native resolution.
        poses: keyframe ``cam_from_world`` :class:`Pose` (M,), float64.
        global_descriptors: ``(M, D)`` float32.
        options: the :class:`DatabaseOptions` it was built with.
    """

    def __init__(self, path: str | Path, device: str | torch.device = "cpu", cache_size: int = 64):
        self.file = DatabaseFile(path)
        self.path = Path(path)
        self.device = torch.device(device)
        self.fingerprint = self.file.fingerprint
        self.options = DatabaseOptions(**self.fingerprint["options"])
        self.names = self.file.names
        self.cameras = Camera(torch.from_numpy(self.file.cameras))
        self.poses = Pose(
            torch.from_numpy(self.file.R_cam_from_world),
            torch.from_numpy(self.file.t_cam_from_world),
        )
        self.global_descriptors = torch.from_numpy(self.file.global_descriptors).float().to(device)
        self._cache: OrderedDict[int, Keyframe] = OrderedDict()
        self._points: dict[int, torch.Tensor] = {}
        self.cache_size = cache_size

    def __len__(self) -> int:
        return len(self.names)

    def keyframe(self, index: int) -> Keyframe:
        """The cached data of keyframe ``index`` (kept in a small LRU in memory)."""
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        record = self.file.keyframe(index)

        def tensor(x: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(x).to(self.device, torch.float32)

        keyframe = Keyframe(
            p3d=torch.from_numpy(record.p3d).to(self.device),
            hypercolumn=tensor(record.hypercolumn),
            features=tuple(tensor(f) for f in record.features),
            confidences=tuple(tensor(c) for c in record.confidences),
        )
        self._cache[index] = keyframe
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return keyframe

    def keyframe_points(self, index: int) -> torch.Tensor:
        """The world points ``(N, 3)`` (float64, CPU) of keyframe ``index``, without its features
        (cached: cheap to read for many keyframes)."""
        if index not in self._points:
            self._points[index] = torch.from_numpy(self.file.keyframe_points(index))
        return self._points[index]

    def close(self) -> None:
        self.file.close()

    @classmethod
    def build(
        cls,
        path: str | Path,
        sfm: str | Path,
        images: str | Path,
        net: torch.nn.Module,
        options: DatabaseOptions | None = None,
        rebuild: bool = False,
        device: str | torch.device = "cpu",
        compute_dtype: torch.dtype | None = None,
        progress: bool = True,
    ) -> MapDatabase:
        """Open the cache at ``path`` if it is valid for these inputs, else (re)build it.

        Args:
            path: the database file (``.h5``).
            sfm: COLMAP model directory; images: the image root its names are relative to.
            net: a :class:`~dran_lightning.models.DRANNet` (its weights are fingerprinted).
            options: :class:`DatabaseOptions`.
            rebuild: rebuild even when the cache was made with other weights.
            device: where the network runs and the opened database lives.
            compute_dtype: network compute dtype (None = float32; bfloat16 under autocast).
            progress: show a tqdm bar while building.

        Raises:
            FileNotFoundError / ValueError: a bad model or image root (``io.colmap.read_model``),
                an unreadable keyframe image, or a cache built with other weights.
        """
        options = options or DatabaseOptions()
        path, sfm, images = Path(path), Path(sfm), Path(images)
        model = read_model(sfm, images)
        wanted = fingerprint(sfm, images, model.image_names, net, options, compute_dtype)
        existing = read_fingerprint(path)
        if existing == wanted:
            return cls(path, device)
        if existing is not None:
            if existing.get("weights") != wanted["weights"] and not rebuild:
                raise ValueError(
                    f"the map database {path} was built with other network weights (hash "
                    f"{str(existing.get('weights'))[:12]}, these are {wanted['weights'][:12]}); "
                    "pass rebuild=True (--rebuild-database) to rebuild it or choose another path"
                )
            changed = [k for k in wanted if existing.get(k) != wanted[k]]
            logger.info("map database %s is out of date (%s): rebuilding", path, ", ".join(changed))

        net = net.eval().to(device)
        with DatabaseWriter(
            path,
            wanted,
            model.image_names,
            model.cameras,
            model.R_cam_from_world,
            model.t_cam_from_world,
            half=options.half,
        ) as writer:
            todo = sorted(set(range(model.num_images)) - writer.done())
            if len(todo) < model.num_images:
                logger.info(
                    "resuming %s: %d of %d keyframes left", path, len(todo), model.num_images
                )
            for index in tqdm(todo, desc="map database", disable=not progress, unit="image"):
                writer.write(
                    index,
                    process_keyframe(model, index, images, net, options, device, compute_dtype),
                )
            writer.finalize()
        return cls(path, device)


@torch.no_grad()
def process_keyframe(
    model, index, images, net, options, device, compute_dtype, channels_last: bool = True
) -> KeyframeRecord:
    """Run the network on keyframe ``index`` of an ``SfMModel`` and sample it at its points
    (on a channels-last image by default, as the queries: see ``DRANNet.forward``)."""
    name = model.image_names[index]
    try:
        image = read_image(images / name)
        camera = Camera(torch.from_numpy(model.cameras[index]), model.camera_models[index])
        tensor, camera = prepare_image(image, camera, options.resize_max)
    except (FileNotFoundError, ValueError) as err:
        raise type(err)(f"keyframe {name!r} of the model {model.path}: {err}") from err
    layout = torch.channels_last if channels_last else torch.contiguous_format
    out = net(
        tensor[None].to(device).contiguous(memory_format=layout),
        outputs=("global", "hypercolumn", "features"),
        hypercolumn=options.hypercolumn,
        compute_dtype=compute_dtype,
    )
    point_index = model.observed_points(index, options.min_track_length)
    p3d = torch.from_numpy(model.points3D[point_index])
    pose = Pose(
        torch.from_numpy(model.R_cam_from_world[index]),
        torch.from_numpy(model.t_cam_from_world[index]),
    )
    samples = sample_at_points(
        out.hypercolumn[0],
        [f[0] for f in out.features],
        [c[0] for c in out.confidences],
        camera,
        pose,
        p3d,
        options.pad,
    )
    keep = samples.valid.cpu().numpy()

    def array(x: torch.Tensor) -> np.ndarray:
        return x.float().cpu().numpy()[keep]

    return KeyframeRecord(
        point_index=point_index[keep],
        p3d=model.points3D[point_index[keep]],
        hypercolumn=array(samples.hypercolumn),
        features=tuple(array(f) for f in samples.features),
        confidences=tuple(array(c) for c in samples.confidences),
        global_descriptor=out.global_descriptor[0].float().cpu().numpy(),
    )
