"""The body model adapter: Anny with the CMU mocap rig. The only module that imports ``anny``.

Conventions (see docs/formats.md):
- metres, Z up, the body faces -Y, its left side is +X;
- ``betas``: Anny's six phenotype values (gender, age, muscle, weight, height, proportions) in [0, 1];
- a pose is one local rotation per bone, as an axis-angle vector in world-aligned axes,
  relative to the rig's rest pose, plus a root translation (see :func:`forward_kinematics`).

The functions below the :class:`BodyModel` class are pure functions over tensors, usable
with any skeleton; the class binds them to Anny.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from gdna_cli.errors import BetasError
from gdna_cli.rotations import rotvec_to_matrix

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np

RIG = "cmu_mb"
TOPOLOGY = "anny-noeyes-notongue"
BETA_NAMES = ("gender", "age", "muscle", "weight", "height", "proportions")
NUM_BETAS = len(BETA_NAMES)
# The middle of every phenotype range: Anny's neutral adult.
NEUTRAL_BETAS = (0.5,) * NUM_BETAS

CACHE_ENV = "GDNA_CACHE_DIR"
DEFAULT_CACHE_DIR = Path.home() / ".cache" / "gdna-cli"


@dataclasses.dataclass(frozen=True)
class BodyConfig:
    """How the canonical (model) space is posed and how auxiliary samples are drawn."""

    # Canonical pose: the rest A-pose with the legs spread sideways so that they do not touch,
    # as in SNARF/gDNA (hips rotated by about +-0.5 rad about the forward axis on SMPL).
    canonical_leg_spread_deg: float = 30.0
    # Joints closer than this to their parent's head (metres) are the same joint (e.g. the
    # CMU hip joints at the pelvis) and carry no joint-skinning target.
    coincident_joint_tol: float = 1e-4


def cache_dir() -> Path:
    """The one directory gdna-cli caches to: ``$GDNA_CACHE_DIR`` or ``~/.cache/gdna-cli``.

    Anny's built model data lives in its ``anny/`` subfolder (several hundred MB).
    """
    return Path(os.environ.get(CACHE_ENV, DEFAULT_CACHE_DIR)).expanduser()


def anny_cache_dir() -> Path:
    return cache_dir() / "anny"


def check_betas(betas: torch.Tensor | np.ndarray | list, *, name: str = "betas") -> torch.Tensor:
    """Validate body-shape parameters and return them as a float32 (B, 6) tensor.

    Accepts (6,) or (B, 6). Raises :class:`BetasError` with a one-line message otherwise.
    """
    t = torch.as_tensor(betas, dtype=torch.float32)
    if t.ndim == 1:
        t = t[None]
    if t.ndim != 2 or t.shape[-1] != NUM_BETAS:
        raise BetasError(f"{name} must have {NUM_BETAS} values ({', '.join(BETA_NAMES)}), got shape {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise BetasError(f"{name} contains NaN or infinite values")
    bad = (t < 0) | (t > 1)
    if bad.any():
        b, i = (int(v) for v in bad.nonzero()[0])
        raise BetasError(f"{name}: {BETA_NAMES[i]} = {float(t[b, i]):g} is outside [0, 1]")
    return t


# --------------------------------------------------------------------------------------
# Pure functions over tensors
# --------------------------------------------------------------------------------------


def forward_kinematics(
    rotvec: torch.Tensor, transl: torch.Tensor, joints: torch.Tensor, parents: tuple[int, ...]
) -> torch.Tensor:
    """Bone transforms mapping rest-pose points to posed points.

    rotvec: (B, J, 3) local rotations, axis-angle in world-aligned axes, relative to the rest pose;
    transl: (B, 3) root translation; joints: (B, J, 3) rest joint positions (bone heads);
    parents: parent index per bone, -1 for the root (index 0), parents before children.
    Returns (B, J, 4, 4) transforms A_j with A_j = A_p(j) [R_j | h_j - R_j h_j] and
    A_0 = [R_0 | h_0 + t - R_0 h_0]: bone j rotates about its own rest head.
    """
    rot = rotvec_to_matrix(rotvec)  # (B, J, 3, 3)
    trans = joints - (rot @ joints[..., None])[..., 0]  # (B, J, 3)
    trans = torch.cat([trans[:, :1] + transl[:, None], trans[:, 1:]], dim=1)
    local = _homogeneous(rot, trans)
    chain = [local[:, 0]]
    for j in range(1, len(parents)):
        chain.append(chain[parents[j]] @ local[:, j])
    return torch.stack(chain, dim=1)


def _homogeneous(rot: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
    """rot: (..., 3, 3), trans: (..., 3) -> (..., 4, 4)."""
    top = torch.cat([rot, trans[..., None]], dim=-1)
    bottom = torch.zeros(top.shape[:-2] + (1, 4), dtype=top.dtype, device=top.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def linear_blend_skinning(points: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Linear blend skinning.

    points: (B, N, 3); weights: (N, J) or (B, N, J); transforms: (B, J, 4, 4) -> (B, N, 3).
    """
    blended = torch.einsum("...nj,bjik->bnik", weights, transforms[..., :3, :])  # (B, N, 3, 4)
    return (blended[..., :3] @ points[..., None])[..., 0] + blended[..., 3]


def transform_points(transforms: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply one rigid transform per point. transforms: (..., 4, 4), points: (..., 3) -> (..., 3)."""
    return (transforms[..., :3, :3] @ points[..., None])[..., 0] + transforms[..., :3, 3]


def bone_samples(heads: torch.Tensor, tails: torch.Tensor, per_bone: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Points spread evenly along every bone segment, for the bone-occupancy loss.

    heads, tails: (B, J, 3). Returns points (B, J * per_bone, 3) and the bone index of each
    point (J * per_bone,). A point on bone j moves rigidly with bone j.
    """
    t = torch.linspace(0.0, 1.0, per_bone, dtype=heads.dtype, device=heads.device)
    pts = heads[:, :, None] + t[None, None, :, None] * (tails - heads)[:, :, None]
    index = torch.arange(heads.shape[1], device=heads.device).repeat_interleave(per_bone)
    return pts.reshape(heads.shape[0], -1, 3), index


def joint_skinning_targets(
    heads: torch.Tensor, parents: tuple[int, ...], tol: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Points at the joints with their target skinning weights (half on each adjacent bone).

    heads: (B, J, 3). Joints that coincide with their parent's head (closer than tol) are skipped.
    Returns points (B, K, 3), weights (K, J), and the child bone of each target (K,), which
    moves the point rigidly.
    """
    num = heads.shape[1]
    rows, child = [], []
    for j in range(1, num):
        if (heads[:, j] - heads[:, parents[j]]).norm(dim=-1).max() < tol:
            continue
        w = torch.zeros(num, dtype=heads.dtype, device=heads.device)
        w[j] = 0.5
        w[parents[j]] = 0.5
        rows.append(w)
        child.append(j)
    idx = torch.tensor(child, device=heads.device)
    return heads[:, idx], torch.stack(rows), idx


# --------------------------------------------------------------------------------------
# Anny
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class RestBody:
    """The body of given betas in the rig's rest pose.

    vertices: (B, V, 3); joints: (B, J, 3) bone heads; tails: (B, J, 3) bone tails.
    """

    vertices: torch.Tensor
    joints: torch.Tensor
    tails: torch.Tensor


class BodyModel:
    """Anny (rig ``cmu_mb``, topology ``anny-noeyes-notongue``) in float32.

    Attributes: ``bone_names`` (J,), ``parents`` (J,), ``faces`` (F, 3) int64,
    ``skinning_weights`` (V, J): the ground-truth skinning weights, the same for every betas.
    """

    def __init__(self, device: torch.device | str = "cpu", config: BodyConfig | None = None):
        self.config = config or BodyConfig()
        self.device = torch.device(device)
        self._anny = _build_anny().to(self.device)
        self.bone_names: tuple[str, ...] = tuple(self._anny.bone_labels)
        self.parents: tuple[int, ...] = tuple(int(p) for p in self._anny.bone_parents)
        self.faces: torch.Tensor = self._anny.get_triangular_faces().long()
        self.skinning_weights: torch.Tensor = self._anny.dense_vertex_bone_weights.float()
        self.num_bones = len(self.bone_names)
        self.num_vertices = int(self.skinning_weights.shape[0])

    # -- rest shape ---------------------------------------------------------------------
    def rest(self, betas: torch.Tensor) -> RestBody:
        """The rest-pose body for betas (B, 6) or (6,), differentiable in betas."""
        betas = betas if isinstance(betas, torch.Tensor) and betas.requires_grad else check_betas(betas)
        betas = betas.to(self.device, torch.float32)
        if betas.ndim == 1:
            betas = betas[None]
        # Anny's forward would also skin the rest body by its default pose (4/5 of its time, 69 against 14 ms
        # for 13 bodies on one thread); the rest model alone is the same tensors (test_body.py checks it).
        _, phenotype, local, facial = self._anny.get_tensor_inputs(None, betas, None, None)
        coeffs = self._anny._get_phenotype_blendshape_coefficients(phenotype, local, facial)
        out = self._anny.get_rest_model(coeffs)
        return RestBody(out["rest_vertices"], out["rest_bone_heads"], out["rest_bone_tails"])

    def neutral_betas(self, batch: int = 1) -> torch.Tensor:
        return torch.tensor([NEUTRAL_BETAS] * batch, dtype=torch.float32, device=self.device)

    # -- posing -------------------------------------------------------------------------
    def bone_transforms(self, joints: torch.Tensor, rotvec: torch.Tensor, transl: torch.Tensor | None = None) -> torch.Tensor:
        """joints: (B, J, 3) rest joints; rotvec: (B, J, 3); transl: (B, 3) -> (B, J, 4, 4)."""
        if transl is None:
            transl = torch.zeros(rotvec.shape[0], 3, dtype=rotvec.dtype, device=rotvec.device)
        joints, rotvec = torch.broadcast_tensors(joints, rotvec)
        return forward_kinematics(rotvec, transl.expand(rotvec.shape[0], 3), joints, self.parents)

    def posed_vertices(self, betas: torch.Tensor, rotvec: torch.Tensor, transl: torch.Tensor | None = None) -> torch.Tensor:
        """The posed naked body. betas: (B, 6); rotvec: (B, J, 3); transl: (B, 3) -> (B, V, 3)."""
        rest = self.rest(betas)
        transforms = self.bone_transforms(rest.joints, rotvec, transl)
        return linear_blend_skinning(rest.vertices.expand(transforms.shape[0], -1, -1), self.skinning_weights, transforms)

    def posed_joints(self, joints: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
        """joints: (B, J, 3) rest joints; transforms: (B, J, 4, 4) -> (B, J, 3) posed joints."""
        return transform_points(transforms, joints)

    def anny_posed_vertices(self, betas: torch.Tensor, rotvec: torch.Tensor, transl: torch.Tensor) -> torch.Tensor:
        """Anny's own forward pass for the same pose, for checking our LBS against it.

        Our convention equals Anny's ``local-ref`` parameterisation with the root's delta
        translation being the posed root head, h_0 + transl.
        """
        betas = check_betas(betas).to(self.device)
        rest = self.rest(betas)
        delta = _homogeneous(rotvec_to_matrix(rotvec), torch.zeros_like(rotvec))
        delta[:, 0, :3, 3] = rest.joints[:, 0] + transl
        out = self._anny(pose_parameters=delta, phenotype_kwargs=betas, pose_parameterization="local-ref")
        return out["vertices"]

    # -- canonical space ----------------------------------------------------------------
    def canonical_rotvec(self) -> torch.Tensor:
        """The canonical pose (J, 3): the rest A-pose with the legs spread sideways."""
        rotvec = torch.zeros(self.num_bones, 3, device=self.device)
        angle = torch.deg2rad(torch.tensor(self.config.canonical_leg_spread_deg)).item()
        # A rotation about the forward axis (Y) by -angle swings the left leg (+X side) outward.
        rotvec[self.bone_index("LeftUpLeg"), 1] = -angle
        rotvec[self.bone_index("RightUpLeg"), 1] = angle
        return rotvec

    def canonical_transforms(self, joints: torch.Tensor) -> torch.Tensor:
        """joints: (B, J, 3) rest joints -> (B, J, 4, 4) rest-to-canonical bone transforms."""
        return self.bone_transforms(joints, self.canonical_rotvec().expand(joints.shape[0], -1, -1))

    def canonical_vertices(self, betas: torch.Tensor) -> torch.Tensor:
        """The body in the canonical pose. betas: (B, 6) -> (B, V, 3)."""
        return self.posed_vertices(betas, self.canonical_rotvec().expand(check_betas(betas).shape[0], -1, -1))

    def canonical_bone_samples(self, betas: torch.Tensor, per_bone: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Points on the bones in canonical pose: (B, J * per_bone, 3) and bone index (J * per_bone,)."""
        rest = self.rest(betas)
        pts, index = bone_samples(rest.joints, rest.tails, per_bone)
        transforms = self.canonical_transforms(rest.joints)
        return transform_points(transforms[:, index], pts), index

    def canonical_joint_targets(self, betas: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Joint points in canonical pose (B, K, 3) and their target skinning weights (K, J)."""
        rest = self.rest(betas)
        pts, weights, child = joint_skinning_targets(rest.joints, self.parents, self.config.coincident_joint_tol)
        transforms = self.canonical_transforms(rest.joints)
        return transform_points(transforms[:, child], pts), weights

    def bone_index(self, name: str) -> int:
        return self.bone_names.index(name)


def anny_cache_is_built() -> bool:
    """Whether Anny's model data is already in the cache (so loading takes a second, not a minute)."""
    return any(anny_cache_dir().glob("v*/build_compact_model_data_*.safetensors"))


@functools.lru_cache(maxsize=1)
def _build_anny():
    import anny  # the only place gdna-cli imports anny
    import anny.paths

    anny.paths.set_anny_cache_path(anny_cache_dir())
    model = anny.Anny(rig=RIG, topology=TOPOLOGY, skinning_method="lbs")
    return model.to(torch.float32)


@functools.lru_cache(maxsize=4)
def load_body_model(device: str = "cpu") -> BodyModel:
    """The process-wide body model, built on first use with a status line while Anny builds its cache."""
    if anny_cache_is_built():
        return BodyModel(device)
    from rich.console import Console

    console = Console(stderr=True)
    with console.status(f"Building the Anny body model cache in {anny_cache_dir()} (first use only, about a minute)..."):
        return BodyModel(device)


def anny_version() -> str:
    import importlib.metadata

    return importlib.metadata.version("anny")
