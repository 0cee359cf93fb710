"""The map database: per keyframe of a COLMAP model, everything a query needs, computed once.

For every registered image ("keyframe") :meth:`MapDatabase.build` runs the network once and stores
its global descriptor and, for the 3D points it observes (track length >= ``min_track_length``,
3 as the reference), the hypercolumn samples used for sparse-to-dense matching and the alignment
features and confidences of the 3 levels used by the LM refinement (``features.sample_at_points``);
which points are kept, and which of them the LM may use, is ``DatabaseOptions.point_set``
(``features.select_points``).

Storage (``DatabaseOptions.storage``, ``io.database_file``): "exact" keeps the float32 samples;
"compact" (the default) keeps the hypercolumns as int8 coordinates in the map's leading principal
directions and the features and confidences as int8 and uint8. Its basis is fitted when a build
starts, on the samples of ``BASIS_KEYFRAMES`` keyframes spread over the model (their network pass
runs once more), and kept by whatever continues that file: a resumed build, a rewrite that
copies records, the ranks of a multi-process build (a rank takes the layout of another's share
made for the same inputs; the merge takes a share's records only in the final file's layout).

The cache file (``io.database_file``: resumable, written atomically, checksummed, signed):

- ``rebuild=True`` is decided before anything is read: the file at ``path`` is never opened (it
  may be garbage) and a new one is built (a partial build of exactly these inputs is resumed);
- a file that cannot be read or fails its checksum is rebuilt, a keyframe record that fails its
  checksum when it is read is recomputed and the file rewritten, each with a warning;
- changed model files or options rebuild the file (the storage, compact or exact, is one of the
  options: ``DatabaseOptions.storage``); a changed image recomputes its keyframe only
  (the other records are copied), and a partial build keeps its records across such changes;
- a file made with other network weights or with the other hypercolumn kind is never replaced
  without ``rebuild=True`` (``ValueError``): the default paths differ by kind, an explicit path
  holds one kind;
- processes share a database: whoever has to write it takes the lock ``<path>.lock`` (see
  ``io.file_lock``) and the others wait, then open what it wrote, so two processes starting on
  a new database both finish with the same file;
- without a path, ``Localizer.load_map`` keeps it under :func:`default_database_path`, outside the
  dataset (which may be read-only).
"""

from __future__ import annotations

import functools
import glob
import hashlib
import logging
import os
from collections import OrderedDict
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
import torch
from tqdm import tqdm

from dran_lightning.geometry import Camera, Pose
from dran_lightning.io.colmap import SfMModel, model_files, read_model
from dran_lightning.io.database_file import (
    FORMAT_VERSION,
    STORAGES,
    CompactLayout,
    CompactRecord,
    DamagedDatabaseError,
    DatabaseFile,
    DatabaseWriter,
    KeyframeRecord,
    PartialBuild,
    Storage,
    file_signature,
    partial_path,
    share_path,
    state_dict_hash,
)
from dran_lightning.io.file_lock import BuildLock
from dran_lightning.io.images import read_image
from dran_lightning.models import MULTISCALE

from .features import (
    DESCRIPTORS,
    POINT_SETS,
    RESIZE_MODES,
    Descriptor,
    PointSet,
    ResizeMode,
    prepare_image,
    run_network,
    sample_at_points,
    select_points,
)
from .screen_bounds import leading_directions, unit_rows

logger = logging.getLogger(__name__)


def _cache_dir() -> Path:
    """``$XDG_CACHE_HOME/dran_lightning`` (default ``~/.cache/dran_lightning``)."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "dran_lightning"


#: Seconds a process waits for another one that builds the same database without writing
#: anything (``DRAN_DATABASE_LOCK_TIMEOUT`` overrides it); a build that progresses is waited for.
LOCK_TIMEOUT = 1800.0


@dataclass(frozen=True)
class DatabaseOptions:
    """How keyframes are processed (part of the cache fingerprint).

    Attributes:
        hypercolumn: "full" (2048 * width channels) or "light" (1280 * width).
        min_track_length: points seen by fewer images of the whole model are dropped.
        resize_max: longer image side before the network (None = native size).
        resize: "ours" (``INTER_AREA``, crop to a multiple of 16) or "reference" (``INTER_LINEAR``
            only above ``resize_max``, no crop; ``features.prepare_image``), for keyframes and
            queries alike.
        point_set: the points kept per keyframe: "ours" (valid in the hypercolumn and at the 3
            LM levels, by increasing point index) or "reference" (every point valid in the
            hypercolumn, in the order of the image's 2D points; the LM uses those valid at every
            level; ``features.select_points``).
        descriptor: the retrieval descriptor of keyframes and queries: "regions" (ours: GeM of
            the hypercolumn over the image's quarters, ``models.retrieval.regional_descriptor``)
            or "global" (the network's GeM of conv5, the reference's); ``features.run_network``.
        multiscale: "global" descriptors as the mean of scales 1, 1/sqrt 2 and 1/2 (cirtorch's
            multi-scale, as the reference's retrieval; ``DRANNet(scales=MULTISCALE)``), for
            keyframes and queries alike; else one scale (ours).
        pad: border in pixels at every level inside which samples are invalid.
        storage: "compact" (hypercolumns as int8 coordinates in the map's leading principal
            directions, as many as ``COMPACT_ENERGY`` needs, matched in that subspace; features
            int8, confidences uint8, each point's world coordinates once: at most 1 KB per
            observation at full width) or "exact" (float32 samples as the network gave them;
            the reference presets' choice). ``io.database_file`` describes both.
        half: with the exact storage, store hypercolumns and features as float16 (half the
            disk and memory).
    """

    #: Fields a :class:`~dran_lightning.localization.Localizer` sets itself (the hypercolumn kind
    #: of its mode, the border pad of its checkpoint's LM): not options of a command.
    DERIVED: ClassVar[tuple[str, ...]] = ("hypercolumn", "pad")

    hypercolumn: Literal["full", "light"] = "full"
    min_track_length: int = 3
    resize_max: int | None = 1024
    resize: ResizeMode = "ours"
    point_set: PointSet = "ours"
    descriptor: Descriptor = "regions"
    multiscale: bool = False
    pad: int = 2
    storage: Storage = "compact"
    half: bool = False

    def __post_init__(self):
        for name, choices in (
            ("hypercolumn", ("full", "light")),
            ("resize", RESIZE_MODES),
            ("point_set", POINT_SETS),
            ("descriptor", DESCRIPTORS),
            ("storage", STORAGES),
        ):
            if getattr(self, name) not in choices:
                raise ValueError(f"{name} must be one of {choices}, got {getattr(self, name)!r}")
        if self.min_track_length < 1 or self.pad < 0:
            raise ValueError(
                f"need min_track_length >= 1 and pad >= 0, got {self.min_track_length}, {self.pad}"
            )
        if self.resize_max is not None and self.resize_max < 16:
            raise ValueError(f"resize_max must be >= 16 or None, got {self.resize_max}")
        if self.multiscale and self.descriptor != "global":
            raise ValueError(
                "multiscale averages the 'global' descriptor over image scales; the "
                f"{self.descriptor!r} descriptor has one scale: pass descriptor='global' with it"
            )
        if self.half and self.storage != "exact":
            raise ValueError(
                "half stores the exact storage's float32 arrays as float16; the compact storage "
                "quantises itself: pass storage='exact' (--storage exact) with half"
            )


@dataclass(frozen=True)
class Keyframe:
    """One keyframe's cached data as float32 tensors on the database device (N points)."""

    p3d: torch.Tensor  # (N, 3) float64 world coordinates
    hypercolumn: torch.Tensor  # (N, Ch); compact storage: (N, d) in MapDatabase.basis
    features: tuple[torch.Tensor, ...]  # per level (N, C_l), L2-normalised
    confidences: tuple[torch.Tensor, ...]  # per level (N,)
    lm_valid: torch.Tensor | None = None  # (N,) bool, the points the LM may use; None = all
    point_index: torch.Tensor | None = None  # (N,) int64 CPU, the points' indices in the model


def default_database_path(sfm: str | Path, images: str | Path, hypercolumn: str) -> Path:
    """Where a map's database lives when no path is given.

    ``$XDG_CACHE_HOME/dran_lightning/databases/<model folder>-<key>/dran-<hypercolumn>.h5``
    (``~/.cache`` without ``XDG_CACHE_HOME``), the key the first 16 hex digits of the sha256 of
    the absolute model and image root paths: one file per map, image root and hypercolumn kind,
    never inside the dataset.
    """
    sfm, images = Path(sfm).resolve(), Path(images).resolve()
    key = hashlib.sha256(f"{sfm}\n{images}".encode()).hexdigest()[:16]
    return _cache_dir() / "databases" / f"{sfm.name}-{key}" / f"dran-{hypercolumn}.h5"


def lock_timeout() -> float:
    """:data:`LOCK_TIMEOUT`, or the seconds in ``DRAN_DATABASE_LOCK_TIMEOUT``."""
    value = os.environ.get("DRAN_DATABASE_LOCK_TIMEOUT")
    if value is None:
        return LOCK_TIMEOUT
    try:
        seconds = float(value)
    except ValueError:
        seconds = float("nan")
    if not seconds > 0 or seconds == float("inf"):
        raise ValueError(
            f"DRAN_DATABASE_LOCK_TIMEOUT must be a positive number of seconds, got {value!r}"
        )
    return seconds


def warn_if_pointless(model: SfMModel, options: DatabaseOptions) -> None:
    """Warn when ``min_track_length`` leaves the map, or some keyframes, without any point."""
    mtl = options.min_track_length
    if not (model.track_lengths >= mtl).any():
        logger.warning(
            "none of the %d points of the model %s is seen by %d or more images "
            "(min_track_length): the map database holds no 3D point, so no query can get a "
            "pose from PnP or refinement; use a model with longer tracks or a lower "
            "min_track_length",
            len(model.track_lengths),
            model.path,
            mtl,
        )
        return
    empty = [n for i, n in enumerate(model.image_names) if not len(model.observed_points(i, mtl))]
    if empty:
        logger.warning(
            "%d of %d keyframes of the model %s see no point with a track of %d or more images "
            "(e.g. %s): they can be retrieved but give no pose",
            len(empty),
            model.num_images,
            model.path,
            mtl,
            empty[0],
        )


def _intact(source: DatabaseFile, index: int) -> bool:
    try:
        source.keyframe(index)
    except DamagedDatabaseError:
        return False
    return True


def _identity(path: Path) -> tuple[int, int] | None:
    """(inode, mtime_ns) of a file, None when absent: tells whether it was replaced."""
    try:
        stat = path.stat()
    except OSError:
        return None
    return stat.st_ino, stat.st_mtime_ns


@dataclass
class _Job:
    """The inputs of one map database and how to write it (``build`` and repairs)."""

    path: Path
    images: Path
    sfm: Path
    net: torch.nn.Module
    options: DatabaseOptions
    device: torch.device
    compute_dtype: torch.dtype | None
    progress: bool
    lock_timeout: float
    workers: int = 0
    batch_size: int = 1
    #: the layout of the compact file at ``path`` made for these inputs (set by :meth:`examine`):
    #: a rewrite keeps it, so that the records it copies stay valid.
    known_layout: CompactLayout | None = None
    #: the COLMAP model, read when first needed (:attr:`model`): a valid database opens
    #: without reading it, which takes seconds for a map of thousands of keyframes.
    loaded: SfMModel | None = None

    @property
    def model(self) -> SfMModel:
        """The COLMAP model (``io.colmap.read_model``, checked against the image root)."""
        if self.loaded is None:
            self.loaded = read_model(self.sfm, self.images)
            warn_if_pointless(self.loaded, self.options)
        return self.loaded

    @functools.cached_property
    def weights(self) -> str:
        return state_dict_hash(self.net.state_dict())

    def compact_layout(self) -> CompactLayout:
        """The :class:`CompactLayout` of a new compact build: :attr:`known_layout`, else the
        layout of a rank's share made for these inputs, else a basis fitted on the hypercolumns
        of up to ``BASIS_KEYFRAMES`` keyframes spread evenly over the model (:func:`fit_basis`),
        with the model's points.

        Raises:
            FileNotFoundError / ValueError: none of those keyframes can be processed.
        """
        if self.known_layout is not None:
            return self.known_layout
        wanted = self.fingerprint()[0]
        for path in self.shares():  # the ranks of a build share one layout
            try:
                share = PartialBuild(path)
            except (OSError, DamagedDatabaseError):
                continue
            with share:
                if share.fingerprint == wanted and share.layout is not None:
                    return share.layout
        model, samples, failures = self.model, [], []
        count = min(BASIS_KEYFRAMES, model.num_images)
        picks = np.unique(np.linspace(0, model.num_images - 1, count).round().astype(int))
        net = self.net.eval().to(self.device)
        for index in picks.tolist():
            try:
                record = process_keyframe(
                    model, index, self.images, net, self.options, self.device, self.compute_dtype
                )
            except (OSError, ValueError) as err:
                failures.append(err)
                continue
            samples.append(record.hypercolumn)
        if not samples:
            raise failures[0]
        return CompactLayout(fit_basis(np.concatenate(samples)), model.points3D)

    def lock(self) -> BuildLock:
        progress = (partial_path(self.path), self.path)
        return BuildLock(self.path.with_name(self.path.name + ".lock"), self.lock_timeout, progress)

    def fingerprint(self, known: dict | None = None) -> tuple[dict, dict]:
        """The fingerprint of these inputs and the model files' signatures (``known``: earlier
        signatures, whose hashes are reused for unchanged files)."""
        signatures = {
            p.name: file_signature(p, (known or {}).get(p.name)) for p in model_files(self.sfm)
        }
        fingerprint = {
            "compute_dtype": str(self.compute_dtype or torch.float32),
            "format": FORMAT_VERSION,
            "model": {name: s["sha256"] for name, s in signatures.items()},
            "weights": self.weights,
            "options": asdict(self.options),
        }
        return fingerprint, signatures

    def current(self, index: int, known: dict, name: str | None = None) -> dict | None:
        """The signature of keyframe ``index``'s image (``name``, default the model's) if its
        content is still ``known``'s."""
        try:
            name = self.model.image_names[index] if name is None else name
            signature = file_signature(self.images / name, known)
        except OSError:
            return None
        return signature if signature["sha256"] == known.get("sha256") else None

    def examine(self, rebuild: bool, report: bool = True) -> tuple[DatabaseFile | None, set[int]]:
        """The file at ``path`` if it was made for these inputs, with its keyframes whose
        images changed since; (None, set()) when it is absent, damaged or out of date.
        ``report``: log why it is rebuilt or partly recomputed (the look inside the build lock
        does; the quick look before taking it does not, so that each reason is said once).

        Raises:
            ValueError: it was made with other weights or the other hypercolumn kind (only
                without ``rebuild``).
        """
        path = self.path
        warning, info = (logging.WARNING, logging.INFO) if report else (logging.DEBUG,) * 2
        try:
            source = DatabaseFile(path)
        except FileNotFoundError:
            return None, set()
        except ValueError as err:
            logger.log(warning, "map database %s is not usable (%s): rebuilding it", path, err)
            return None, set()
        wanted, _ = self.fingerprint(source.model_signatures)
        existing = source.fingerprint
        if existing != wanted:
            source.close()
            kind, other = wanted["options"]["hypercolumn"], existing.get("options", {})
            if not rebuild and existing.get("weights") != wanted["weights"]:
                raise ValueError(
                    f"the map database {path} was built with other network weights (hash "
                    f"{str(existing.get('weights'))[:12]}, these are {wanted['weights'][:12]}); "
                    "pass rebuild=True (--rebuild-database) to rebuild it or choose another path"
                )
            if not rebuild and other.get("hypercolumn", kind) != kind:
                raise ValueError(
                    f"the map database {path} holds {other['hypercolumn']} hypercolumns, not "
                    f"{kind} ones: choose another path for the {kind} database (one file per "
                    "kind) or pass rebuild=True (--rebuild-database) to replace it"
                )
            changed = [k for k in wanted if existing.get(k) != wanted[k]]
            if "options" in changed:  # which ones, e.g. "options: storage compact -> exact"
                fields = [f"{k} {other.get(k)} -> {v}" for k, v in wanted["options"].items()
                          if other.get(k) != v]  # fmt: skip
                changed[changed.index("options")] = f"options: {', '.join(fields)}"
            logger.log(
                info, "map database %s is out of date (%s): rebuilding", path, ", ".join(changed)
            )
            return None, set()
        self.known_layout = source.layout
        signatures = enumerate(zip(source.names, source.image_signatures, strict=True))
        stale = {i for i, (name, s) in signatures if self.current(i, s, name) is None}
        if stale:
            logger.log(
                info,
                "map database %s: %d of %d keyframe images changed: recomputing them",
                path,
                len(stale),
                len(source.names),
            )
        return source, stale

    def write(self, source: DatabaseFile | None, skip: set[int]) -> None:
        """Write the database (hold :meth:`lock`): resume a partial build of these inputs, copy
        the intact records of ``source`` whose images are unchanged (except ``skip``), compute
        the others.

        Raises:
            FileNotFoundError / ValueError: keyframes that cannot be processed (all of them are
                named; the partial build keeps every other record for the next run).
        """
        fingerprint, signatures = self.fingerprint(source.model_signatures if source else None)
        with self._writer(self.path, fingerprint, signatures) as writer:
            if writer.images:
                logger.info("resuming %s: %d keyframes already done", self.path, len(writer.images))
            todo = [i for i in range(self.model.num_images) if i not in writer.images]
            todo = self._merge_shares(todo, writer, fingerprint)
            if source is not None:
                todo = [i for i in todo if i in skip or not self._copy(source, i, writer)]
            self._compute(todo, writer)
            writer.finalize()
        for share in self.shares():
            share.unlink()  # merged

    def shares(self) -> list[Path]:
        """The partial files of the ranks of a multi-process build of this database."""
        return sorted(self.path.parent.glob(f"{glob.escape(self.path.name)}.rank*.partial"))

    def _merge_shares(
        self, todo: list[int], writer: DatabaseWriter, fingerprint: dict
    ) -> list[int]:
        """Write the records of ``todo`` that the ranks' shares hold for these inputs, in index
        order (so the file is the one a single process writes); the others are returned."""
        found: dict[int, tuple[PartialBuild, dict]] = {}
        opened = []
        try:
            for path in self.shares():
                try:
                    share = PartialBuild(path)
                except OSError as err:
                    logger.warning("share %s of a build is unreadable (%s): ignoring it", path, err)
                    continue
                opened.append(share)
                if share.fingerprint == fingerprint and same_layout(share.layout, writer.layout):
                    found.update({i: (share, known) for i, known in share.images.items()})
            left = []
            for index in todo:
                share, known = found.get(index, (None, None))
                signature = None if share is None else self.current(index, known)
                try:
                    if signature is not None:
                        writer.write(index, share.record(index), signature)
                        continue
                except DamagedDatabaseError as err:
                    logger.warning("%s: computing it again", err)
                left.append(index)
            return left
        finally:
            for share in opened:
                share.close()

    def write_share(self, rank: int, world_size: int, todo: list[int]) -> None:
        """Compute rank ``rank``'s share of ``todo`` (every ``world_size``-th keyframe) into
        :func:`~dran_lightning.io.database_file.share_path`, resuming an earlier share of the
        same inputs (the build that follows merges the shares: :meth:`_merge_shares`)."""
        mine = [i for i in todo if i % world_size == rank]
        if not mine:
            return
        share = replace(self, path=share_path(self.path, rank))
        with share.lock(), self._writer(share.path, *self.fingerprint()) as writer:
            self._compute([i for i in mine if i not in writer.images], writer)

    def _writer(self, path: Path, fingerprint: dict, signatures: dict) -> DatabaseWriter:
        """The writer of ``path`` for these inputs, without the resumed records whose images
        changed since."""
        model = self.model
        writer = DatabaseWriter(
            path, fingerprint, signatures, model.image_names, model.cameras,
            model.R_cam_from_world, model.t_cam_from_world, half=self.options.half,
            layout=self.compact_layout if self.options.storage == "compact" else None,
        )  # fmt: skip
        for index, known in list(writer.images.items()):
            if self.current(index, known) is None:
                writer.discard(index)
        return writer

    def _copy(self, source: DatabaseFile, index: int, writer: DatabaseWriter) -> bool:
        """Copy one record of ``source`` if it is intact and its image unchanged."""
        signature = self.current(index, source.image_signatures[index])
        if signature is None:
            return False
        if not same_layout(source.layout, writer.layout):
            return False  # coordinates in another basis
        try:
            record = source.keyframe(index)
        except DamagedDatabaseError as err:
            logger.warning("%s: recomputing it", err)
            return False
        writer.write(index, record, signature)
        return True

    def _compute(self, todo: list[int], writer: DatabaseWriter) -> None:
        """Compute the records of keyframes ``todo`` and write each as it is done: the images
        are read and resized by ``workers`` DataLoader processes while the network runs on up
        to ``batch_size`` keyframes of one size at a time.

        Raises:
            FileNotFoundError / ValueError: keyframes that cannot be processed (all named; the
                others are written first).
        """
        model, failures = self.model, []
        net = self.net.eval().to(self.device)
        loader = torch.utils.data.DataLoader(
            KeyframeImages(model, todo, self.images, self.options),
            batch_size=self.batch_size,
            num_workers=self.workers,
            collate_fn=list,
        )
        bar = tqdm(total=len(todo), desc="map database", disable=not self.progress, unit="image")
        with bar:
            for batch in loader:
                failures += [item.error for item in batch if item.error is not None]
                for group in _same_size(item for item in batch if item.error is None):
                    records = process_keyframes(
                        model, group, net, self.options, self.device, self.compute_dtype
                    )
                    for item, record in zip(group, records, strict=True):
                        writer.write(item.index, record, item.signature)
                bar.update(len(batch))
        if failures:
            shown = "; ".join(str(e) for e in failures[:3]) + (" ..." if len(failures) > 3 else "")
            raise type(failures[0])(
                f"{len(failures)} of {model.num_images} keyframes could not be processed "
                f"(the {len(writer.images)} others are kept in {writer.partial} for the next "
                f"run): {shown}"
            )


class MapDatabase:
    """A built database, opened for queries.

    Attributes:
        names: keyframe image names (M,).
        cameras: :class:`Camera` (M,) of the keyframes at their native resolution.
        poses: keyframe ``cam_from_world`` :class:`Pose` (M,), float64.
        global_descriptors: ``(M, D)`` float32.
        options: the :class:`DatabaseOptions` it was built with.
        basis: ``(Ch, d)`` float32 on the device, the subspace of a compact database's
            hypercolumns (its keyframes' ``hypercolumn`` are coordinates in it, matched there:
            ``matching.match_sparse_to_dense(basis=...)``); None for the exact storage.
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
        layout = self.file.layout
        self.basis = None if layout is None else torch.from_numpy(layout.basis).to(self.device)
        self._cache: OrderedDict[int, Keyframe] = OrderedDict()
        self._points: dict[int, torch.Tensor] = {}
        self.cache_size = cache_size
        self._job: _Job | None = None

    default_path = staticmethod(default_database_path)

    def __len__(self) -> int:
        return len(self.names)

    def keyframe(self, index: int) -> Keyframe:
        """The cached data of keyframe ``index`` (kept in a small LRU in memory).

        A record that fails its checksum is recomputed and the file rewritten (with a warning)
        when the database was opened by :meth:`build`.

        Raises:
            DamagedDatabaseError: a damaged record of a database opened directly.
        """
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        try:
            record = self.file.keyframe(index)
        except DamagedDatabaseError as err:
            if self._job is None:
                raise DamagedDatabaseError(
                    err.path, f"{err.problem}; rebuild it (MapDatabase.build)", index
                ) from err
            self._repair(index, err)
            record = self.file.keyframe(index)

        keyframe = self._keyframe_of(record)
        self._cache[index] = keyframe
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return keyframe

    def _keyframe_of(self, record: KeyframeRecord | CompactRecord) -> Keyframe:
        """The :class:`Keyframe` of a record as read (a compact one dequantised)."""

        def tensor(x: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(x).to(self.device, torch.float32)

        lm_valid = torch.from_numpy(np.asarray(record.lm_valid, dtype=bool))
        lm_valid = None if bool(lm_valid.all()) else lm_valid.to(self.device)
        if isinstance(record, CompactRecord):
            levels = range(len(record.features))
            return Keyframe(
                p3d=torch.from_numpy(self.file.layout.points3D[record.point_index]).to(self.device),
                hypercolumn=tensor(record.coordinates()),
                features=tuple(tensor(record.feature_values(level)) for level in levels),
                confidences=tuple(tensor(record.confidence_values(level)) for level in levels),
                lm_valid=lm_valid,
                point_index=torch.from_numpy(record.point_index.astype(np.int64)),
            )
        return Keyframe(
            p3d=torch.from_numpy(record.p3d).to(self.device),
            hypercolumn=tensor(record.hypercolumn),
            features=tuple(tensor(f) for f in record.features),
            confidences=tuple(tensor(c) for c in record.confidences),
            lm_valid=lm_valid,
            point_index=torch.from_numpy(np.asarray(record.point_index, dtype=np.int64)),
        )

    def describe(self) -> str:
        """The storage of the database, for a run summary."""
        if self.basis is None:
            kind = "float16" if self.options.half else "float32"
            return f"map database: exact storage ({kind})"
        channels, dims = self.basis.shape
        return (
            f"map database: compact storage (hypercolumns as int8 coordinates in {dims} of "
            f"{channels} principal directions, features int8, confidences uint8)"
        )

    def observed_in_keypoint_order(self, index: int) -> torch.Tensor:
        """The ids (as ``Keyframe.point_index``) of every point keyframe ``index`` observes with
        a track of at least ``min_track_length``, in the order of its 2D points: the points its
        record keeps and those it drops (invalid in its maps), for the reference's order of the
        candidates' points (``rerank.reference_order``). The COLMAP model is read once.

        Raises:
            ValueError: a database opened without its model (not by :meth:`build`).
        """
        if self._job is None:
            raise ValueError(
                f"{self.path}: the order of a keyframe's 2D points needs the COLMAP model; open "
                "the database with MapDatabase.build (Localizer.load_map)"
            )
        points = self._job.model.observed_points(index, self.options.min_track_length, "keypoints")
        return torch.from_numpy(points)

    def keyframe_points(self, index: int) -> torch.Tensor:
        """The world points ``(N, 3)`` (float64, CPU) of keyframe ``index``, without its features
        (cached: cheap to read for many keyframes)."""
        if index not in self._points:
            self._points[index] = torch.from_numpy(self.file.keyframe_points(index))
        return self._points[index]

    def _repair(self, index: int, err: DamagedDatabaseError) -> None:
        """Rewrite the file with keyframe ``index`` recomputed (another process may have).

        Raises:
            DamagedDatabaseError: the file cannot be rewritten (e.g. a read-only folder).
        """
        logger.warning("%s: recomputing it and rewriting the database", err)
        self.file.close()
        try:
            with self._job.lock():
                source, stale = self._job.examine(rebuild=False)
                try:
                    if source is None or index in stale or not _intact(source, index):
                        self._job.write(source, stale | {index})
                finally:
                    if source is not None:
                        source.close()
        except OSError as failure:
            raise DamagedDatabaseError(
                err.path, f"{err.problem}; it cannot be rewritten ({failure})", index
            ) from failure
        finally:
            self.file = DatabaseFile(self.path)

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
        workers: int | None = None,
        batch_size: int | None = None,
    ) -> MapDatabase:
        """Open the cache at ``path`` if it is valid for these inputs, else (re)build it (see
        the module docstring: damage, changed inputs, other processes). A build first takes
        the records that the ranks of a multi-process build wrote (:meth:`build_share`).

        Args:
            path: the database file (``.h5``).
            sfm: COLMAP model directory; images: the image root its names are relative to.
            net: a :class:`~dran_lightning.models.DRANNet` (its weights are fingerprinted).
            options: :class:`DatabaseOptions`.
            rebuild: build a new file without reading the one at ``path`` (which may have been
                made with other weights or the other hypercolumn kind, or be garbage).
            device: where the network runs and the opened database lives.
            compute_dtype: network compute dtype (None = float32; bfloat16 under autocast).
            progress: show a tqdm bar while building.
            workers: DataLoader processes that read and resize the keyframe images while the
                network runs (None: :func:`build_defaults`).
            batch_size: keyframes of one size per network pass (None: :func:`build_defaults`).

        Raises:
            FileNotFoundError / ValueError: a bad model or image root (``io.colmap.read_model``),
                unreadable keyframe images (all named), or without ``rebuild`` a cache built with
                other weights or the other hypercolumn kind.
            TimeoutError: another process holds the build lock and writes nothing.
        """
        job = _job(path, sfm, images, net, options, device, compute_dtype, progress, workers,
                   batch_size)  # fmt: skip
        replaced = _identity(job.path) if rebuild else None
        if not rebuild and _valid_as_is(job):
            return cls._opened(job)
        with job.lock():
            # Another process may have written it while this one waited for the lock.
            source, stale = None, set()
            if not rebuild or _identity(job.path) != replaced:
                source, stale = job.examine(rebuild)
                if source is not None and not stale:
                    source.close()
                    return cls._opened(job)
            try:
                job.write(source, stale)
            finally:
                if source is not None:
                    source.close()
        return cls._opened(job)

    @staticmethod
    def build_share(
        path: str | Path,
        sfm: str | Path,
        images: str | Path,
        net: torch.nn.Module,
        options: DatabaseOptions | None = None,
        rank: int = 0,
        world_size: int = 1,
        rebuild: bool = False,
        **settings,
    ) -> None:
        """Rank ``rank`` of ``world_size`` processes computes its share of the database at
        ``path`` (keyframes ``rank``, ``rank + world_size``, ... that the file lacks) into its
        own partial file (``io.database_file.share_path``), resumable as a build is; once
        every rank has, :meth:`build` in one process merges the shares in keyframe order into
        the file a single process would write. Nothing is computed for a valid database.
        Arguments as :meth:`build`; ``settings``: its ``device``, ``compute_dtype``,
        ``progress``, ``workers`` and ``batch_size``.
        """
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is not one of {world_size} processes")
        job = _job(path, sfm, images, net, options, **settings)
        source, stale = (None, set()) if rebuild else job.examine(rebuild=False, report=False)
        if source is not None:
            source.close()
        todo = sorted(stale) if source is not None else range(job.model.num_images)
        job.write_share(rank, world_size, list(todo))

    @classmethod
    def _opened(cls, job: _Job) -> MapDatabase:
        db = cls(job.path, job.device)
        db._job = job
        return db


def build_defaults(device: str | torch.device) -> tuple[int, int]:
    """``(workers, batch_size)`` of a build on ``device``. On a GPU: 4 reading processes
    feeding batches of 8 keyframes. On the CPU: none and one, as reading and resizing a
    640x480 keyframe takes about 3 % of the network's time there, and one keyframe per pass
    keeps every record independent of the batch it was computed in (a multi-process build
    writes the file of a single process)."""
    if torch.device(device).type == "cuda":
        return min(4, os.cpu_count() or 1), 8
    return 0, 1


def _job(path, sfm, images, net, options, device="cpu", compute_dtype=None, progress=True,
         workers=None, batch_size=None) -> _Job:  # fmt: skip
    """The :class:`_Job` of :meth:`MapDatabase.build` and :meth:`MapDatabase.build_share`."""
    options = options or DatabaseOptions()
    if not Path(sfm).is_dir():
        read_model(sfm, images)  # its error names what is missing
    default_workers, default_batch = build_defaults(device)
    return _Job(
        Path(path), Path(images), Path(sfm), net, options, torch.device(device), compute_dtype,
        progress, lock_timeout(),
        default_workers if workers is None else workers,
        default_batch if batch_size is None else batch_size,
    )  # fmt: skip


def _valid_as_is(job: _Job) -> bool:
    """Whether the file of ``job`` exists and holds every record valid for its inputs (looked
    at without the build lock, nothing reported)."""
    source, stale = job.examine(rebuild=False, report=False)
    if source is None:
        return False
    source.close()
    return not stale


#: Keyframes whose hypercolumn samples a compact database's basis is fitted on (spread evenly
#: over the model), at most ``BASIS_SAMPLES`` samples of them, with ``BASIS_ITERATIONS`` steps
#: of subspace iteration (``screen_bounds.leading_directions``).
BASIS_KEYFRAMES = 8
BASIS_SAMPLES = 16384
BASIS_ITERATIONS = 4
#: A compact database keeps the fewest leading directions, in steps of ``COMPACT_STEP``, that
#: hold ``COMPACT_ENERGY`` of its samples' energy (the embedded model: 256 of 512, 99.995 %;
#: 192 hold 99.65 % and keep 97 % of the matches against 99.9 % with 256, before int8), and at
#: most ``COMPACT_MAX_DIMS``: 576 bytes, with the features' 288 and 36 bytes of scales,
#: confidences and index, stay under 1 KB per observation at full width.
COMPACT_ENERGY = 0.9999
COMPACT_STEP = 32
COMPACT_MAX_DIMS = 576


def fit_basis(samples: np.ndarray) -> np.ndarray:
    """The orthonormal ``(C, d)`` float32 basis of a compact database from hypercolumn samples
    ``(n, C)``: the leading principal directions of the normalised rows (``BASIS_SAMPLES`` of
    them evenly spaced), as many as ``COMPACT_ENERGY`` needs within ``COMPACT_MAX_DIMS`` (fewer
    where the samples span fewer; ``COMPACT_STEP`` leading axes where there is no sample)."""
    channels = samples.shape[1]
    if not len(samples):
        return np.eye(channels, min(channels, COMPACT_STEP), dtype=np.float32)
    rows = torch.from_numpy(np.asarray(samples, np.float32))
    rows = unit_rows(rows[torch.linspace(0, len(rows) - 1, min(len(rows), BASIS_SAMPLES)).long()])
    basis = leading_directions(rows, min(channels, COMPACT_MAX_DIMS), BASIS_ITERATIONS)
    captured = (rows @ basis).square().sum(dim=0).cumsum(0) / rows.square().sum()
    enough = (captured >= COMPACT_ENERGY).nonzero()
    dims = int(enough[0]) + 1 if len(enough) else basis.shape[1]
    dims = min(basis.shape[1], -(-dims // COMPACT_STEP) * COMPACT_STEP)
    return basis[:, :dims].numpy().astype(np.float32)


def same_layout(a: CompactLayout | None, b: CompactLayout | None) -> bool:
    """Whether two files' records are in one layout (both exact, or one basis and points)."""
    if a is b:  # e.g. a rewrite's layout taken from the file it copies (no array compared)
        return True
    if a is None or b is None:
        return False
    return all(np.array_equal(x, y) for x, y in zip(a.arrays().values(), b.arrays().values()))


def descriptor_scales(options: DatabaseOptions) -> tuple[float, ...]:
    """The image scales of the global descriptors of a database (and of its queries)."""
    return MULTISCALE if options.multiscale else (1.0,)


@dataclass(frozen=True)
class PreparedKeyframe:
    """A keyframe image ready for the network, or why it is not.

    Attributes:
        index: the keyframe's row in the model.
        image: ``(3, H, W)`` float32 RGB in [0, 1] at network resolution; None with ``error``.
        camera: its :class:`Camera` at that resolution; None with ``error``.
        signature: ``io.database_file.file_signature`` of the image file.
        error: the ``FileNotFoundError`` / ``ValueError`` that names the keyframe, or None.
    """

    index: int
    image: torch.Tensor | None
    camera: Camera | None
    signature: dict | None
    error: Exception | None = None


def read_keyframe(model: SfMModel, index: int, images: Path, options: DatabaseOptions):
    """Keyframe ``index``'s image read and prepared as the queries are (``prepare_image``):
    ``(image (3, H, W), camera)``.

    Raises:
        FileNotFoundError / ValueError: naming the keyframe and the model.
    """
    name = model.image_names[index]
    try:
        image = read_image(images / name)
        camera = Camera(torch.from_numpy(model.cameras[index]), model.camera_models[index])
        return prepare_image(image, camera, options.resize_max, options.resize)
    except (FileNotFoundError, ValueError) as err:
        raise type(err)(f"keyframe {name!r} of the model {model.path}: {err}") from err


class KeyframeImages(torch.utils.data.Dataset):
    """Keyframes ``indices`` of a model as :class:`PreparedKeyframe` items, for the
    DataLoader of a build (its workers read and resize while the network runs)."""

    def __init__(self, model: SfMModel, indices, images: Path, options: DatabaseOptions):
        self.model, self.indices, self.images, self.options = model, list(indices), images, options

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> PreparedKeyframe:
        index = self.indices[i]
        try:
            signature = file_signature(self.images / self.model.image_names[index])
            image, camera = read_keyframe(self.model, index, self.images, self.options)
        except (OSError, ValueError) as err:
            return PreparedKeyframe(index, None, None, None, err)
        return PreparedKeyframe(index, image, camera, signature)


def _same_size(items) -> list[list[PreparedKeyframe]]:
    """Consecutive runs of items whose images have one size (one network batch each)."""
    groups: list[list[PreparedKeyframe]] = []
    for item in items:
        if groups and groups[-1][0].image.shape == item.image.shape:
            groups[-1].append(item)
        else:
            groups.append([item])
    return groups


@torch.no_grad()
def process_keyframes(
    model, items, net, options, device, compute_dtype, channels_last: bool = True
) -> list[KeyframeRecord]:
    """Run the network once on prepared keyframes of one size and sample each at its points
    (on channels-last images by default, as the queries: see ``DRANNet.forward``)."""
    out = run_network(
        net,
        torch.stack([item.image for item in items]),
        options.hypercolumn,
        descriptor_scales(options),
        compute_dtype,
        device,
        channels_last,
        descriptor=options.descriptor,
    )
    return [
        keyframe_record(model, item.index, item.camera, out, b, options)
        for b, item in enumerate(items)
    ]


def process_keyframe(
    model, index, images, net, options, device, compute_dtype, channels_last: bool = True
) -> KeyframeRecord:
    """:func:`process_keyframes` of keyframe ``index`` read from ``images``."""
    image, camera = read_keyframe(model, index, images, options)
    item = PreparedKeyframe(index, image, camera, None)
    return process_keyframes(model, [item], net, options, device, compute_dtype, channels_last)[0]


def keyframe_record(model, index, camera, out, b, options) -> KeyframeRecord:
    """The record of keyframe ``index`` from item ``b`` of the network's output ``out``."""
    # the reference's points come in the order of the image's 2D points (docs/reference.md §4.1)
    order = "keypoints" if options.point_set == "reference" else "index"
    point_index = model.observed_points(index, options.min_track_length, order)
    p3d = torch.from_numpy(model.points3D[point_index])
    pose = Pose(
        torch.from_numpy(model.R_cam_from_world[index]),
        torch.from_numpy(model.t_cam_from_world[index]),
    )
    samples = sample_at_points(
        out.hypercolumn[b],
        [f[b] for f in out.features],
        [c[b] for c in out.confidences],
        camera,
        pose,
        p3d,
        options.pad,
    )
    keep, lm_valid = (x.cpu().numpy() for x in select_points(samples, options.point_set))

    def array(x: torch.Tensor) -> np.ndarray:
        return x.float().cpu().numpy()[keep]

    return KeyframeRecord(
        point_index=point_index[keep],
        p3d=model.points3D[point_index[keep]],
        hypercolumn=array(samples.hypercolumn),
        features=tuple(array(f) for f in samples.features),
        confidences=tuple(array(c) for c in samples.confidences),
        global_descriptor=out.global_descriptor[b].float().cpu().numpy(),
        lm_valid=lm_valid,
    )
