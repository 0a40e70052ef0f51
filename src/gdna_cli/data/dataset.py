"""The training ``Dataset`` over the cached scans of one split, and its loaders.

The :class:`ScanDataset` draws each sample's random subset from
``np.random.default_rng([seed, epoch, index])`` only, so samples do not depend on the number of
loader workers or DDP ranks; call :func:`set_loader_epoch` at the start of every epoch.
"""

from __future__ import annotations

import collections
import copy
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.utils.data

from gdna_cli.data.cache import SamplingConfig, cache_is_current, cache_key, cache_path, npz_views, prepare_dataset
from gdna_cli.data.scans import DEFAULT_SPLIT, ScanEntry, list_scans
from gdna_cli.errors import GdnaError

__all__ = [
    "ScanDataset",
    "make_loader",
    "set_loader_epoch",
]

# ---------------------------------------------------------------------------------------
# Constants
# ---------------------------------------------------------------------------------------

# Bodies per call of the body model when precomputing rest joints and bone transforms.
BODY_BATCH = 64
# Cache files a dataset keeps memory-mapped at once (one file descriptor each), per process.
MAX_OPEN_CACHES = 128


# ---------------------------------------------------------------------------------------
# The training dataset
# ---------------------------------------------------------------------------------------


class ScanDataset(torch.utils.data.Dataset):
    """Per-step random subsamples of the cached scans of one split.

    Item ``i`` (``len = num_scans * repeats``) is scan ``i % num_scans``; its random draws come
    from ``np.random.default_rng([seed, epoch, i])`` only. A sample is a dict of tensors:

    - ``points`` (P, 3) float32, P = near_per_step + uniform_per_step (near first), posed space;
    - ``occupancy`` (P,) float32, 1 inside;
    - ``betas`` (6,), ``rotvec`` (J, 3), ``transl`` (3,): the scan's body params;
    - ``bone_transforms`` (J, 4, 4): rest -> posed, for the rest joints of the scan's betas;
    - ``rest_joints`` (J, 3); ``index`` () int64: the scan's index (row of the latent table);
    - with ``include_normals`` (fine stage): ``surface_points`` / ``surface_normals``
      (surface_per_step, 3), one ``normal_map`` (S, S, 3) uint8, its ``view_yaw_deg`` (),
      ``view_index`` () int64, and the framing ``view_center`` (3,), ``view_half_extent`` ().

    prepare: compute missing or stale caches first (else raise :class:`GdnaError` for them).
    Under DDP, prepare on one rank before the others build their datasets.
    """

    def __init__(
        self,
        data_dir: Path | str,
        split: str | None = DEFAULT_SPLIT,
        config: SamplingConfig | None = None,
        *,
        seed: int = 0,
        include_normals: bool = False,
        repeats: int = 1,
        body: Any = None,
        prepare: bool = True,
        workers: int | None = None,
        cache_dir: Path | str | None = None,
        progress: bool = True,
    ):
        self.data_dir = Path(data_dir)
        self.config = config or SamplingConfig()
        self.seed = int(seed)
        self.epoch = 0
        self.include_normals = include_normals
        self.repeats = int(repeats)
        if self.repeats < 1:
            raise GdnaError(f"repeats must be >= 1, got {repeats}")
        if self.seed < 0:
            raise GdnaError(f"seed must be >= 0, got {seed}")
        if include_normals and self.config.views < 1:
            raise GdnaError("the fine stage needs normal maps: sampling config views must be >= 1")
        if prepare:
            prepared = prepare_dataset(self.data_dir, self.config, workers=workers, split=split,
                                       cache_dir=cache_dir, progress=progress)
            self.entries, self.cache_paths = prepared.entries, prepared.cache_paths
        else:
            entries = list_scans(self.data_dir, split=split, check_meshes=False)
            self.entries, self.cache_paths = entries, self._existing_caches(entries, cache_dir)
        self._load_params(body)
        self._open: collections.OrderedDict[int, dict[str, np.ndarray]] = collections.OrderedDict()

    def _existing_caches(self, entries: list[ScanEntry], cache_dir: Path | str | None) -> dict[str, Path]:
        paths = {e.id: cache_path(self.data_dir, e.id, cache_dir) for e in entries}
        stale = [e.id for e in entries if not cache_is_current(paths[e.id], cache_key(e, self.config))]
        if stale:
            raise GdnaError(f"{self.data_dir}: {len(stale)} scans have no up-to-date cache (first: {stale[0]}); "
                            "prepare the dataset first")
        return paths

    def _load_params(self, body: Any) -> None:
        """Stack the body params and precompute rest joints and bone transforms, batched."""
        if body is None:
            from gdna_cli.body import load_body_model

            body = load_body_model()
        self.betas = torch.from_numpy(np.stack([e.params.betas for e in self.entries]))
        self.rotvec = torch.from_numpy(np.stack([e.params.rotvec for e in self.entries]))
        self.transl = torch.from_numpy(np.stack([e.params.transl for e in self.entries]))
        joints, transforms = [], []
        with torch.no_grad():
            for start in range(0, len(self.entries), BODY_BATCH):
                rows = slice(start, start + BODY_BATCH)
                rest = body.rest(self.betas[rows].to(body.device)).joints
                transforms.append(body.bone_transforms(rest, self.rotvec[rows].to(body.device),
                                                       self.transl[rows].to(body.device)).cpu())
                joints.append(rest.cpu())
        self.rest_joints = torch.cat(joints)  # (N, J, 3)
        self.bone_transforms = torch.cat(transforms)  # (N, J, 4, 4)

    def subset(self, indices: list[int]) -> ScanDataset:
        """The same dataset restricted to the scans at ``indices`` (in that order), sharing the caches."""
        part = copy.copy(self)
        part._open = collections.OrderedDict()  # keyed by position
        part.entries = [self.entries[i] for i in indices]
        part.cache_paths = {e.id: self.cache_paths[e.id] for e in part.entries}
        rows = torch.as_tensor(indices, dtype=torch.long)
        for name in ("betas", "rotvec", "transl", "rest_joints", "bone_transforms"):
            setattr(part, name, getattr(self, name)[rows])
        return part

    # -- sizes and epochs ----------------------------------------------------------------
    @property
    def num_scans(self) -> int:
        return len(self.entries)

    @property
    def ids(self) -> list[str]:
        return [e.id for e in self.entries]

    def __len__(self) -> int:
        return self.num_scans * self.repeats

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose random draws the next iteration uses (epoch >= 0)."""
        if int(epoch) < 0:
            raise ValueError(f"epoch must be >= 0, got {epoch}")
        self.epoch = int(epoch)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_open"] = collections.OrderedDict()  # memory maps are reopened in each worker process
        return state

    # -- sampling ------------------------------------------------------------------------
    def _arrays(self, scan: int) -> dict[str, np.ndarray]:
        """The cache arrays of one scan, memory-mapped; at most MAX_OPEN_CACHES files stay open."""
        arrays = self._open.pop(scan, None)
        if arrays is None:
            arrays = npz_views(self.cache_paths[self.entries[scan].id])
        self._open[scan] = arrays
        while len(self._open) > MAX_OPEN_CACHES:
            self._open.popitem(last=False)
        return arrays

    def sample_rng(self, index: int) -> np.random.Generator:
        """The generator of item ``index`` in the current epoch."""
        return np.random.default_rng([self.seed, self.epoch, int(index)])

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not 0 <= index < len(self):
            raise IndexError(index)
        scan = index % self.num_scans
        rng = self.sample_rng(index)
        arrays = self._arrays(scan)
        cfg = self.config
        near = _pick(rng, len(arrays["near_points"]), cfg.near_per_step)
        uniform = _pick(rng, len(arrays["uniform_points"]), cfg.uniform_per_step)
        points = np.concatenate([arrays["near_points"][near], arrays["uniform_points"][uniform]])
        occupancy = np.concatenate([arrays["near_occupancy"][near], arrays["uniform_occupancy"][uniform]])
        sample = dict(
            points=torch.from_numpy(points),
            occupancy=torch.from_numpy(occupancy),
            betas=self.betas[scan].clone(),
            rotvec=self.rotvec[scan].clone(),
            transl=self.transl[scan].clone(),
            bone_transforms=self.bone_transforms[scan].clone(),
            rest_joints=self.rest_joints[scan].clone(),
            index=torch.tensor(scan, dtype=torch.int64),
        )
        if self.include_normals:
            sample.update(self._normal_sample(arrays, rng))
        return sample

    def _normal_sample(self, arrays: dict[str, np.ndarray], rng: np.random.Generator) -> dict[str, torch.Tensor]:
        rows = _pick(rng, len(arrays["surface_points"]), self.config.surface_per_step)
        view = int(rng.integers(len(arrays["view_yaws_deg"])))
        return dict(
            surface_points=torch.from_numpy(np.ascontiguousarray(arrays["surface_points"][rows])),
            surface_normals=torch.from_numpy(np.ascontiguousarray(arrays["surface_normals"][rows])),
            normal_map=torch.from_numpy(np.array(arrays["normal_maps"][view])),
            view_yaw_deg=torch.tensor(float(arrays["view_yaws_deg"][view])),
            view_index=torch.tensor(view, dtype=torch.int64),
            view_center=torch.from_numpy(np.array(arrays["view_center"])),
            view_half_extent=torch.tensor(float(arrays["view_half_extent"])),
        )


def _pick(rng: np.random.Generator, available: int, count: int) -> np.ndarray:
    """Sorted random row indices (count,): without replacement when enough rows exist.

    Sorted rows read a memory-mapped array front to back.
    """
    if count <= available:
        rows = rng.choice(available, size=count, replace=False)
    else:
        rows = rng.integers(available, size=count)
    return np.sort(rows)


# ---------------------------------------------------------------------------------------
# Loaders
# ---------------------------------------------------------------------------------------


def make_loader(
    dataset: ScanDataset,
    batch_size: int,
    shuffle: bool = True,
    seed: int = 0,
    num_workers: int = 0,
    distributed: bool = False,
    drop_last: bool = False,
) -> torch.utils.data.DataLoader:
    """A DataLoader whose batches depend only on (seed, epoch), never on workers or ranks.

    The order comes from a DistributedSampler (one replica unless ``distributed``: then the
    process group's world size and rank), seeded with ``seed``; call :func:`set_loader_epoch`
    before each epoch. Workers are not persistent, so every epoch's workers see the epoch.
    """
    if distributed:
        sampler = torch.utils.data.DistributedSampler(dataset, shuffle=shuffle, seed=seed, drop_last=drop_last)
    else:
        sampler = torch.utils.data.DistributedSampler(
            dataset, num_replicas=1, rank=0, shuffle=shuffle, seed=seed, drop_last=drop_last
        )
    return torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, sampler=sampler, num_workers=num_workers,
        drop_last=drop_last, persistent_workers=False,
    )


def set_loader_epoch(loader: torch.utils.data.DataLoader, epoch: int) -> None:
    """Set the epoch of a loader's sampler (order) and dataset (random draws)."""
    sampler = loader.sampler
    if hasattr(sampler, "set_epoch"):
        sampler.set_epoch(epoch)
    if hasattr(loader.dataset, "set_epoch"):
        loader.dataset.set_epoch(epoch)

