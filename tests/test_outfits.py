"""Garment families of `gdna synth`: labels, config, proportions, containment, loose shells that pose smoothly.

Meshes are built at 7 mm (as test_synth.py does) so the fast tests stay fast; the 4 mm checks are slow.
"""

import dataclasses

import numpy as np
import pytest
import torch
import trimesh

from gdna_cli.data.garments import LABEL, LABELS, Query
from gdna_cli.data.outfits import (
    BOTTOMS,
    DRESS_LENGTHS,
    HAIR,
    LEGACY_PROPORTIONS,
    TOPS,
    Outfit,
    OutfitConfig,
    pick,
)
from gdna_cli.data.shells import LEG_BONES, Tube
from gdna_cli.data.synth import (
    MAX_GARMENT_OFFSET,
    SynthConfig,
    build_canonical,
    canonical_frame,
    neighbour_average,
    pose_subject,
    within_rings,
)
from gdna_cli.errors import GdnaError
from gdna_cli.geometry import signed_distance

OLD_LABELS = ("skin", "tight-top", "t-shirt", "jacket", "shorts", "trousers", "skirt", "hair-short", "hair-long", "shoes")
NEW_FAMILIES = ("dress", "long-coat", "hoodie", "wide-trousers", "tank-top", "hair-ponytail", "hat")
FAST_VOXEL = 0.007


def only(**tables) -> OutfitConfig:
    """An outfit config that draws exactly the given families: only(tops="dress", hair="hair-ponytail")."""
    fields = {k: ((v, 1.0),) for k, v in tables.items() if k != "hat"}
    if "hat" in tables:
        fields["hat_prob"], fields["hats"] = 1.0, ((tables["hat"], 1.0),)
    else:
        fields["hat_prob"] = 0.0
    return OutfitConfig(**fields)


@pytest.fixture(scope="module")
def frame(body):
    return canonical_frame(body, np.array([0.3, 0.8, 0.5, 0.6, 0.5, 0.5], np.float32))[0]


# --------------------------------------------------------------------------------------
# Labels and config
# --------------------------------------------------------------------------------------


def test_labels_are_appended_and_every_family_has_one():
    assert LABELS[: len(OLD_LABELS)] == OLD_LABELS  # old gt files keep their indices
    assert len(LABELS) - len(OLD_LABELS) >= 6 and set(NEW_FAMILIES) <= set(LABELS[len(OLD_LABELS):])
    for family in TOPS + BOTTOMS + HAIR + ("hat",):
        assert family in LABEL
    assert len(set(LABELS)) == len(LABELS)


@pytest.mark.parametrize("fields, message", [
    (dict(tops=(("cape", 1.0),)), "outfit.tops: unknown family 'cape'"),
    (dict(bottoms=(("shorts", -0.1), ("trousers", 1.0))), "outfit.bottoms: proportions"),
    (dict(hair=(("hair-long", 0.0), ("hair-short", 0.0))), "outfit.hair: proportions"),
    (dict(hair=(("hair-long", float("nan")),)), "outfit.hair: proportions"),
    (dict(dress_lengths=()), "outfit.dress_lengths: needs at least one"),
    (dict(tops=(("dress", 1.0), ("dress", 2.0))), "outfit.tops: a family is listed twice"),
    (dict(tops=("dress",)), "outfit.tops: must be (family, proportion) pairs"),
    (dict(hat_prob=1.5), "outfit.hat_prob: must be a number in [0, 1]"),
    (dict(loose_knee_share=-1), "outfit.loose_knee_share"),
    (dict(bottoms=(("hoodie", 1.0),)), "outfit.bottoms: unknown family 'hoodie'"),
])
def test_bad_outfit_config_is_one_clear_error(fields, message):
    with pytest.raises(GdnaError, match=message.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[").replace("]", r"\]")):
        OutfitConfig(**fields)


def test_default_config_is_valid_and_names_known_families():
    config = SynthConfig().outfit
    assert set(config.proportions("tops")) == set(TOPS) and set(config.proportions("bottoms")) == set(BOTTOMS)
    assert set(config.proportions("hair")) == set(HAIR) and set(config.proportions("dress_lengths")) == set(DRESS_LENGTHS)
    assert abs(sum(config.proportions("tops").values()) - 1.0) < 1e-12


def test_pick_follows_the_proportions():
    rng = np.random.default_rng(0)
    table = (("a", 1.0), ("b", 3.0), ("c", 0.0), ("d", 6.0))
    n = 20000
    draws = [pick(rng, table) for _ in range(n)]
    for name, p in (("a", 0.1), ("b", 0.3), ("c", 0.0), ("d", 0.6)):
        share = draws.count(name) / n
        assert abs(share - p) < 4 * np.sqrt(p * (1 - p) / n) + 1e-9, (name, share)


def test_legacy_proportions_draw_the_old_sequence():
    """With the old proportions, pick consumes and maps the random numbers as the old rng.choice calls did."""
    rng_new, rng_old = np.random.default_rng(5), np.random.default_rng(5)
    old_tops, old_bottoms = (0.35, 0.4, 0.25), (0.3, 0.58, 0.12)
    for _ in range(500):
        assert pick(rng_new, LEGACY_PROPORTIONS.tops) == ("tight-top", "t-shirt", "jacket")[rng_old.choice(3, p=old_tops)]
        assert pick(rng_new, LEGACY_PROPORTIONS.bottoms) == ("shorts", "trousers", "skirt")[rng_old.choice(3, p=old_bottoms)]
        long_hair = rng_old.random() < 0.4
        assert pick(rng_new, LEGACY_PROPORTIONS.hair) == ("hair-long" if long_hair else "hair-short")


# --------------------------------------------------------------------------------------
# Drawn outfits (no meshing)
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("family", ["tops", "bottoms"])
def test_each_family_draws_its_garments(frame, family):
    names = TOPS if family == "tops" else BOTTOMS
    for name in names:
        outfit = Outfit.draw(np.random.default_rng(1), frame, only(**{family: name}))
        labels = outfit.description
        expected = {"skirt": "skirt", "long-coat": "long-coat"}.get(name, name)
        assert expected in labels, (name, labels)
        if name == "dress":
            assert [v.label for v in outfit.volumes if isinstance(v, Tube)] == ["dress"]
        if name in ("skirt", "long-coat"):
            assert [v.label for v in outfit.volumes if isinstance(v, Tube)] == [name]
        if name == "hoodie":
            assert any(v.label == "hoodie" for v in outfit.volumes)  # the hood


def test_hair_and_hats_draw_their_volumes(frame):
    o = Outfit.draw(np.random.default_rng(2), frame, only(hair="hair-ponytail", hat="cap"))
    assert {"hair-ponytail", "hat"} <= set(o.description)
    assert [v.label for v in o.volumes if v.label in ("hair-ponytail", "hat")] == ["hair-ponytail", "hat"]  # tail, peak
    o = Outfit.draw(np.random.default_rng(2), frame, only(hair="hair-short", hat="beanie"))
    assert "hat" in o.description and not any(v.label == "hat" for v in o.volumes)  # a beanie has no peak


def test_offsets_stay_within_the_mesher_bound(frame):
    """Every offset garment stays below MAX_GARMENT_OFFSET (the field's far-away shortcut relies on it)."""
    vertex = np.arange(len(frame.vertices))
    q = Query.at_vertices(frame, vertex)
    worst = 0.0
    for seed in range(12):
        for top, bottom in (("long-coat", "wide-trousers"), ("hoodie", "wide-trousers"), ("jacket", "trousers")):
            outfit = Outfit.draw(np.random.default_rng(seed), frame, only(tops=top, bottoms=bottom, hat="beanie"))
            worst = max(worst, max(float(g.offset(frame, q).max()) for g in outfit.offsets))
    assert 0.03 < worst < MAX_GARMENT_OFFSET


def test_shells_contain_the_rest_body_and_hang_straight(frame):
    """In the rest pose a dress hangs around the body: centred on it, wider than it at every level (a hollow one:
    the body under it is in the air inside the cloth)."""
    hollow = dataclasses.replace(only(tops="dress", dress_lengths="knee"), solid_loose=False)
    outfit = Outfit.draw(np.random.default_rng(3), frame, hollow)
    tube = next(v for v in outfit.volumes if isinstance(v, Tube))
    trunk = np.flatnonzero(frame.trunk_mask())
    rest = frame.rest_points(frame.vertices[trunk], trunk)
    inside = rest[(rest[:, 2] < tube.top_z - 0.05) & (rest[:, 2] > tube.hem_z)]
    d = tube.rest_signed_distance(inside)
    # Body points under the dress are inside the tube's inner wall, not in or outside the cloth.
    centres = np.stack([np.interp(tube.top_z - inside[:, 2], tube.depths, tube.centres[:, c]) for c in range(2)], 1)
    radii = np.stack([np.interp(tube.top_z - inside[:, 2], tube.depths, tube.radii[:, c]) for c in range(2)], 1)
    assert (np.linalg.norm((inside[:, :2] - centres) / radii, axis=1) < 1.0).all()
    assert (d > 0).mean() > 0.999
    # Centred on the body (the old skirt's centre was pulled backwards into a box): within 2 cm.
    hips = frame.joints["Hips"]
    assert np.abs(tube.centres.mean(0) - np.array([hips[0], np.median(inside[:, 1])])).max() < 0.02
    # An A-line: the radius never shrinks toward the hem below the hips.
    below_hips = tube.top_z - tube.depths < hips[2] - 0.05
    assert (np.diff(tube.radii[below_hips], axis=0) > -1e-3).all()


@pytest.mark.parametrize("label", ["dress", "skirt", "long-coat"])
def test_solid_loose_shells_fill_the_tube_and_keep_its_outside(frame, label):
    """solid_loose: the body under the shell is inside the shell's volume (a scan closed under the hem); the same
    draw otherwise (one rng sequence), so the outer wall and everything outside it are unchanged."""
    tables = {"dress": dict(tops="dress", dress_lengths="knee"), "skirt": dict(tops="t-shirt", bottoms="skirt"),
              "long-coat": dict(tops="long-coat", bottoms="trousers")}[label]
    config = only(**tables)
    hollow, solid = (next(v for v in Outfit.draw(np.random.default_rng(3), frame, c).volumes if isinstance(v, Tube))
                     for c in (dataclasses.replace(config, solid_loose=False), config))
    assert config.solid_loose  # the default since 2026-12-25
    assert solid.solid and not hollow.solid and solid.label == hollow.label == label
    assert solid.top_z == hollow.top_z and solid.hem_z == hollow.hem_z and np.array_equal(solid.radii, hollow.radii)
    trunk = np.flatnonzero(frame.trunk_mask())
    rest = frame.rest_points(frame.vertices[trunk], trunk)
    under = rest[(rest[:, 2] < solid.top_z - 0.05) & (rest[:, 2] > solid.hem_z + 0.02)]
    assert len(under) > 100
    assert (hollow.rest_signed_distance(under) > 0).mean() > 0.999  # air between the legs and the cloth
    assert (solid.rest_signed_distance(under) < 0).all()  # filled
    rng = np.random.default_rng(0)
    probe = under + rng.normal(0, 0.2, under.shape)
    probe = probe[(probe[:, 2] < solid.top_z - 0.01) & (probe[:, 2] > solid.hem_z + 0.01)]  # between waist and hem
    hollow_d, solid_d = hollow.rest_signed_distance(probe), solid.rest_signed_distance(probe)
    beyond = solid_d > 0  # outside the outer wall: the two fields agree there
    assert beyond.sum() > 100 and np.allclose(hollow_d[beyond], solid_d[beyond])


def test_leg_blend_weights_and_its_map_do_not_fold(frame):
    """The shell's weights sum to 1, go from the pelvis to the legs, and carry canonical space to the
    rest pose without folding (positive Jacobian determinant everywhere the skirt can be)."""
    outfit = Outfit.draw(np.random.default_rng(4), frame, only(tops="dress", dress_lengths="midi"))
    tube = next(v for v in outfit.volumes if isinstance(v, Tube))
    blend = tube.blend
    rng = np.random.default_rng(0)
    lo = np.array([-0.7, -0.35, tube.z_low])
    hi = np.array([0.7, 0.3, tube.top_z])
    x = rng.uniform(lo, hi, (20000, 3))
    w = blend.weights(x)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)
    assert (w >= -1e-12).all()
    assert w[x[:, 2] > tube.top_z - 1e-3, 0].min() > 0.99  # the pelvis at the waist
    assert w[x[:, 2] < blend.full_z, 0].max() < 1e-9  # the legs below the crotch
    knee = frame.joints["LeftLeg"]
    left = (x[:, 0] > knee[0] + 0.01) & (x[:, 2] < blend.full_z) & (x[:, 2] > knee[2])
    assert left.sum() > 100 and (w[left, 1] + w[left, 2] > 0.999).all()  # beyond the left thigh: the left leg only
    h = 1e-4
    jac = np.stack([(blend.to_rest_points(x + h * e) - blend.to_rest_points(x - h * e)) / (2 * h) for e in np.eye(3)], 2)
    det = np.linalg.det(jac)
    assert det.min() > 0.1, det.min()
    # The lateral blend: the middle follows both legs equally.
    mid = np.abs(x[:, 0] - frame.joints["Hips"][0]) < 1e-3
    if mid.any():
        np.testing.assert_allclose(blend.lateral(x[mid]), 0.5, atol=0.02)
    assert LEG_BONES[0] == "Hips"


# --------------------------------------------------------------------------------------
# Meshes
# --------------------------------------------------------------------------------------


CASES = {
    "dress+ponytail+cap": dict(tops="dress", dress_lengths="midi", hair="hair-ponytail", hat="cap"),
    "hoodie+wide+beanie": dict(tops="hoodie", bottoms="wide-trousers", hair="hair-long", hat="beanie"),
    "coat+trousers": dict(tops="long-coat", bottoms="trousers", hair="hair-short"),
    "tank+skirt": dict(tops="tank-top", bottoms="skirt", hair="hair-long"),
}


def build(body, case, subject=0, voxel=FAST_VOXEL, solid_loose=True):
    outfit = dataclasses.replace(only(**CASES[case]), solid_loose=solid_loose)
    return build_canonical(subject, 11, body, SynthConfig(voxel=voxel, outfit=outfit))


def check_mesh(subj, voxel):
    mesh = trimesh.Trimesh(subj.vertices, subj.faces, process=False)
    assert mesh.is_watertight and mesh.volume > 0 and len(mesh.split(only_watertight=False)) == 1
    d, _, _ = signed_distance(subj.vertices, subj.faces, subj.frame.vertices)
    assert (d < voxel).mean() > 0.999  # the clothes contain the body (bare skin is meshed within a voxel)
    assert mesh.volume > 1.02 * trimesh.Trimesh(subj.frame.vertices, subj.frame.faces, process=False).volume
    np.testing.assert_allclose(subj.weights.sum(1), 1.0, atol=1e-5)
    return mesh


@pytest.fixture(scope="module")
def built(body):
    """The four cases as gdna synth makes them by default (loose shells solid)."""
    return {case: build(body, case) for case in CASES}


@pytest.fixture(scope="module")
def built_hollow(body):
    """The loose-shell cases with hollow shells (--hollow-loose): the cloth wall as designed. A solid shell's cap
    between the legs is a membrane that stretches as the legs part: in the walk, up to 5.9x along an edge, on 25-69
    of the tank+skirt case's 42982 shell edges, all within 7 cm of the midline at the hem."""
    return {case: build(body, case, solid_loose=False) for case in ("dress+ponytail+cap", "tank+skirt")}


@pytest.mark.parametrize("case", list(CASES))
def test_new_families_mesh_watertight_around_the_body_with_their_labels(built, case):
    subj = built[case]
    check_mesh(subj, FAST_VOXEL)
    share = {name: float((subj.labels == LABEL[name]).mean()) for name in LABELS}
    wanted = {"dress+ponytail+cap": ("dress", "hair-ponytail", "hat"), "hoodie+wide+beanie": ("hoodie", "wide-trousers", "hat"),
              "coat+trousers": ("long-coat",), "tank+skirt": ("tank-top", "skirt")}[case]
    for name in wanted:
        assert share[name] > 0.005, (name, share[name])
    if case == "tank+skirt":  # bare arms: the arms are skin
        arms = subj.frame.groups[:, [subj.frame.group_index["arm.L"], subj.frame.group_index["arm.R"]]].sum(1) > 0.9
        _, face, _ = signed_distance(subj.vertices, subj.faces, subj.frame.vertices[arms])
        assert (subj.labels[subj.faces[face, 0]] == LABEL["skin"]).mean() > 0.9


def pose_transforms(body, subj, rotvec):
    """The per-bone canonical -> posed transforms (J, 4, 4) of a pose, as pose_subject uses them."""
    with torch.no_grad():
        joints = torch.from_numpy(subj.rest_joints)[None]
        a_t = body.bone_transforms(joints, torch.from_numpy(rotvec)[None], torch.zeros(1, 3))
        return (a_t[0] @ torch.linalg.inv(torch.from_numpy(subj.canonical_transforms))).double().numpy()


def blend_pose(tube, rel, p):
    """Where LBS with the shell's analytic weights puts canonical points p (N, 3); rel (5, 4, 4) over LEG_BONES."""
    per_bone = np.einsum("kab,nb->nka", rel[:, :3, :3], p) + rel[None, :, :3, 3]
    return np.einsum("nk,nkd->nd", tube.blend.weights(p), per_bone)


def walk_frames(body):
    """Seven frames of the bundled walk: [(frame index, rotvec (J, 3) float32)]."""
    from gdna_cli.formats.poses import load_pose

    walk = load_pose("walk", bone_names=body.bone_names)
    return [(t, walk.rotvec[t].astype(np.float32)) for t in range(0, walk.num_frames, max(walk.num_frames // 6, 1))]


def loose_shell(subj):
    """The subject's loose garment (its Tube) and the vertex mask (V,) of its shell below where it leaves the body."""
    tube = next(v for v in subj.outfit.volumes if isinstance(v, Tube))
    return tube, (subj.labels == LABEL[tube.label]) & (subj.vertices[:, 2] < tube.blend.full_z)


def shell_edges(subj, shell):
    """The mesh edges (E, 2) with both ends in the vertex mask shell (V,)."""
    mesh = trimesh.Trimesh(subj.vertices, subj.faces, process=False)
    return mesh.edges_unique[shell[mesh.edges_unique].all(1)]


def edge_stretch(body, subj, edges, rotvec):
    """Posed over canonical length of each edge (E,) under pose_subject, canonical lengths floored at one voxel."""
    posed, _, _ = pose_subject(subj, body, rotvec, np.zeros(3, np.float32))
    a = np.linalg.norm(subj.vertices[edges[:, 0]] - subj.vertices[edges[:, 1]], axis=1)
    b = np.linalg.norm(posed[edges[:, 0]] - posed[edges[:, 1]], axis=1)
    return b / np.maximum(a, FAST_VOXEL)


@pytest.mark.parametrize("case", ["dress+ponytail+cap", "tank+skirt"])
def test_loose_shells_pose_smoothly(body, built_hollow, case):
    """A walk swings the shell without tearing or folding.

    * Below where it leaves the body, a shell's weights are its smooth analytic blend (Laplacian
      smoothing on the irregular mesh would drift them, and the canonical-to-rest squeeze turns
      drift into folds).
    * That blend's posing map keeps a positive Jacobian determinant (no fold) on the shell.
    * No shell edge stretches past 3 voxels' worth (no tear).
    """
    subj = built_hollow[case]
    tube, shell = loose_shell(subj)
    index = [body.bone_names.index(b) for b in LEG_BONES]
    x = subj.vertices[shell]
    assert len(x) > 1000
    average = neighbour_average(subj.faces, len(subj.vertices))
    away = shell & ~within_rings(~shell, average, SynthConfig().shell_junction_rings + 1)
    assert away.sum() > 0.5 * shell.sum()
    np.testing.assert_allclose(subj.weights[away][:, index], tube.blend.weights(subj.vertices[away]), atol=1e-6)
    edges = shell_edges(subj, shell)
    for t, rotvec in walk_frames(body):
        rel = pose_transforms(body, subj, rotvec)[index]

        h = 1e-4
        jac = np.stack([(blend_pose(tube, rel, x + h * e) - blend_pose(tube, rel, x - h * e)) / (2 * h) for e in np.eye(3)], 2)
        assert np.linalg.det(jac).min() > 0.02, t
        assert edge_stretch(body, subj, edges, rotvec).max() < 3.0, t


def test_rest_pose_shows_the_designed_skirt(body, built_hollow):
    """Posed to rest, the dress's hem is level (it was designed there), not the canonical curve."""
    subj = built_hollow["dress+ponytail+cap"]
    tube = next(v for v in subj.outfit.volumes if isinstance(v, Tube))
    rest_pose = np.zeros((len(body.bone_names), 3), np.float32)
    posed, _, transl = pose_subject(subj, body, rest_pose, np.zeros(3, np.float32))
    lift = transl[2]  # pose_subject stands the scan on z = 0
    on = subj.labels == LABEL["dress"]
    low = posed[on, 2] - lift
    hem = low < np.quantile(low, 0.02)
    assert np.abs(np.quantile(low[hem], 0.5) - tube.hem_z) < 0.01
    canon_low = subj.vertices[on, 2]
    assert np.ptp(low[hem]) < 0.02 < np.ptp(canon_low[canon_low < np.quantile(canon_low, 0.02)])


# --------------------------------------------------------------------------------------
# Slow: production voxels and the default mix
# --------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_new_families_at_4mm(body, case):
    check_mesh(build(body, case, subject=1, voxel=SynthConfig().voxel), SynthConfig().voxel)


@pytest.mark.slow
def test_default_mix_is_varied(frame):
    """Over many draws the default proportions give the clothing types the issue asks to be common."""
    n = 400
    counts = dict(bare_arms=0, bare_legs=0, skirt_or_dress=0, bulky_top=0)
    families = {}
    index = {b: i for i, b in enumerate(frame.bone_names)}
    knee = (frame.to_rest[index["LeftUpLeg"]] @ np.append(frame.joints["LeftLeg"], 1.0))[2]
    for i in range(n):
        o = Outfit.draw(np.random.default_rng([99, i]), frame, SynthConfig().outfit)
        labels = set(o.description)
        for name in labels:
            families[name] = families.get(name, 0) + 1
        tubes = [v for v in o.volumes if isinstance(v, Tube)]
        coat = "long-coat" in labels
        short_bottom = o.offsets[1].label == "shorts" and not tubes
        short_tube = any(t.label in ("skirt", "dress") and t.hem_z > knee - 0.05 for t in tubes)
        counts["bare_arms"] += o.offsets[0].sleeve < 0.5
        counts["bare_legs"] += (short_bottom or short_tube) and not coat
        counts["skirt_or_dress"] += bool(labels & {"skirt", "dress"})
        counts["bulky_top"] += bool(labels & {"jacket", "hoodie", "long-coat"})
    for key, count in counts.items():
        assert count / n > 0.25, (key, count / n)
    expected = SynthConfig().outfit.proportions("tops")
    for name, p in expected.items():
        share = families.get(name, 0) / n
        assert abs(share - p) < 4 * np.sqrt(p * (1 - p) / n), (name, share, p)
    assert dataclasses.asdict(SynthConfig().outfit)["tops"][0][0] == "tight-top"  # serialisable into dataset.json
