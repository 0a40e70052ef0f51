"""Registration stays upright on character meshes made by others (issue 18): a T-posed body in
bulky sleeves (the arm axis the longest), a decimated clothed body of ~1k faces in 10 separate
parts, an A-pose with the head a separate, offset part; each in the six axis orientations
(tests/upright_cases.py builds them from the body model)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from upright_cases import KINDS, UPS, angle_deg, base_mesh, fitted_up, make_case, part_labels, posed_body

from gdna_cli.fit.config import RegistrationConfig

# Two of the 18, of different kinds and orientations, run on every test run (the default config,
# 65-70 s each on the 2-core development machine, unloaded); the other 16 are marked slow. The
# T-pose case ("t-pose", "x") took 148 s there and runs with the slow ones, to keep CI under 20 min.
FAST = {("clothed-lowpoly", "-z"), ("a-pose-head", "y")}
UPRIGHT_DEG = 30.0


@pytest.fixture(scope="module")
def meshes(body):
    """Each kind's mesh in the body frame, built once (decimation takes a few seconds)."""
    return {}


def case(body, meshes, kind, up):
    if kind not in meshes:
        meshes[kind] = base_mesh(body, kind)
    return make_case(body, kind, up, meshes[kind])


def test_cases_are_the_character_meshes_of_the_issue(body, meshes):
    from gdna_cli.fit.scan import RawScan, principal_axes, surface_samples

    for kind, faces, parts in (("t-pose", 3000, 20), ("clothed-lowpoly", 1000, 10), ("a-pose-head", None, 2)):
        c = case(body, meshes, kind, "z")
        assert c.parts == parts
        if faces:
            assert abs(len(c.faces) - faces) < 0.1 * faces
        mesh = trimesh.Trimesh(c.vertices, c.faces, process=False)
        assert not mesh.is_watertight
        assert len(mesh.split(only_watertight=False)) >= parts  # the parts are apart
    # The T-pose's longest principal axis (of area-weighted samples) is its arm axis, not its up.
    c = case(body, meshes, "t-pose", "z")
    samples = surface_samples(RawScan(None, c.vertices, c.faces), 20000, np.random.default_rng(0))
    assert angle_deg(np.abs(principal_axes(samples)[0]), c.true_up) > 60


def test_up_hypotheses_include_the_second_axis_only_when_it_is_about_as_long(body, meshes):
    from gdna_cli.fit.register import up_hypotheses
    from gdna_cli.fit.scan import RawScan, surface_samples

    config = RegistrationConfig()
    for kind, extra in (("t-pose", True), ("clothed-lowpoly", False), ("a-pose-head", False)):
        c = case(body, meshes, kind, "-y")
        samples = surface_samples(RawScan(None, c.vertices, c.faces), 20000, np.random.default_rng(0))
        dirs, names = up_hypotheses(samples, "auto", config)
        assert len(dirs) == (4 if extra else 2), names
        assert min(angle_deg(d, c.true_up) for d in dirs) < 10


@pytest.mark.parametrize("kind", KINDS)
def test_tips_of_a_multi_part_scan_are_its_head_hands_and_feet(body, meshes, kind):
    """The parts are bridged where they come nearest, so geodesics reach every part and the
    extremities are the head, the hands and the feet (not the torso's corners)."""
    from scipy.spatial import cKDTree

    from gdna_cli.fit.register import scan_tips
    from gdna_cli.fit.scan import RawScan, surface_samples

    if kind not in meshes:
        meshes[kind] = base_mesh(body, kind)
    v, f, _parts, _factor = meshes[kind]
    samples = surface_samples(RawScan(None, v, f), 20000, np.random.default_rng(0))
    tips = scan_tips(samples, RegistrationConfig())
    assert len(tips) == 5
    # Label each tip by the part of the nearest vertex of the kind's naked posed body.
    rest = posed_body(body, kind)
    labels, names = part_labels(body, {"head": ("Head", "Neck1"), "hand": tuple(
        b for b in body.bone_names if "Hand" in b or "Thumb" in b or "Finger" in b), "foot": (
        "LeftFoot", "RightFoot", "LeftToeBase", "RightToeBase"), "other": tuple(
        b for b in body.bone_names if not any(k in b for k in ("Head", "Neck1", "Hand", "Thumb", "Finger", "Foot",
                                                                "Toe")))})
    _, nearest = cKDTree(rest).query(tips)
    got = sorted(names[i] for i in labels[nearest])
    assert got == ["foot", "foot", "hand", "hand", "head"], got


def register_case(body, meshes, kind, up, tmp_path, config=RegistrationConfig()):
    from gdna_cli.fit.command import register_scan

    c = case(body, meshes, kind, up)
    path = tmp_path / f"{c.name}.ply"
    trimesh.Trimesh(c.vertices, c.faces, process=False).export(path)
    reg = register_scan(path, config=config, log=lambda m: None)
    return c, reg, fitted_up(body, reg.body_scan)


@pytest.mark.parametrize("kind,up", [pytest.param(k, u, marks=() if (k, u) in FAST else pytest.mark.slow)
                                     for k in KINDS for u in UPS])
def test_registration_ends_upright(body, meshes, kind, up, tmp_path):
    c, reg, found = register_case(body, meshes, kind, up, tmp_path)
    angle = angle_deg(found, c.true_up)
    assert angle < UPRIGHT_DEG, (f"{c.name}: fitted up {np.round(found, 2)} is {angle:.0f} deg from the true up "
                                 f"{np.round(c.true_up, 2)} (start {reg.metrics['start']})")
    assert reg.metrics["up"] == up
