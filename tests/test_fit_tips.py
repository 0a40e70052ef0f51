"""Geodesic extremities (gdna_cli.fit.extremities) and the tips term of body registration."""

from __future__ import annotations

import numpy as np
import torch

from gdna_cli.fit.config import RegistrationConfig
from gdna_cli.fit.extremities import geodesic_extremities, knn_graph, mesh_graph


def star_points(rng) -> tuple[np.ndarray, np.ndarray]:
    """Samples of a ball with five arms of different lengths (a point cloud of their union) and
    the arms' end points (5, 3)."""
    dirs = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -0.6, -0.8], [0, 0, 1.0]])
    lengths = np.array([0.9, 0.8, 0.7, 1.0, 0.6])
    radius, ball = 0.06, 0.2
    pts = [ball * (u / np.linalg.norm(u, axis=1, keepdims=True)) for u in [rng.normal(size=(8000, 3))]]
    for d, length in zip(dirs, lengths):
        d = d / np.linalg.norm(d)
        a = np.cross(d, [0.3, 0.5, 0.8])
        a /= np.linalg.norm(a)
        b = np.cross(d, a)
        t = rng.uniform(0, length, 6000)
        phi = rng.uniform(0, 2 * np.pi, 6000)
        side = t[:, None] * d + radius * (np.cos(phi)[:, None] * a + np.sin(phi)[:, None] * b)
        cap = rng.normal(size=(600, 3))
        cap /= np.linalg.norm(cap, axis=1, keepdims=True)
        cap = length * d + radius * np.where((cap @ d)[:, None] < 0, cap - 2 * (cap @ d)[:, None] * d, cap)
        pts += [side, cap]
    pts = np.concatenate(pts)
    ends = lengths[:, None] * (dirs / np.linalg.norm(dirs, axis=1, keepdims=True))
    # keep the union's surface: drop samples inside the ball or inside another arm
    inside_ball = np.linalg.norm(pts, axis=1) < ball - 1e-6
    return pts[~inside_ball], ends + radius * (ends / np.linalg.norm(ends, axis=1, keepdims=True))


def test_extremities_of_a_star_are_its_arm_tips_farthest_first():
    rng = np.random.default_rng(0)
    pts, tips = star_points(rng)
    index, dist = geodesic_extremities(pts, knn_graph(pts, 8, 0.05), 5, 0.3)
    assert len(index) == 5
    assert np.all(np.diff(dist) <= 0)
    found = pts[index]
    gap = np.linalg.norm(found[:, None] - tips[None], axis=-1)  # (found, true)
    assert np.all(gap.min(1) < 0.03)  # each found tip is an arm's tip ...
    assert sorted(gap.argmin(1).tolist()) == [0, 1, 2, 3, 4]  # ... and every arm is found once
    assert gap.argmin(1)[0] == 3  # the longest arm first


def test_fewer_extremities_than_asked_are_returned_as_found():
    rng = np.random.default_rng(1)
    pts, _ = star_points(rng)
    index, _ = geodesic_extremities(pts, knn_graph(pts, 8, 0.05), 9, 0.3)
    assert len(index) == 5


def test_body_tips_are_feet_hands_and_head_and_found_on_a_posed_scan(body):
    """The rest body's extremities are its five tips; on a posed body's surface samples the scan
    extremities fall within a few cm of the same vertices (geodesics do not change with pose)."""
    import trimesh

    from gdna_cli.fit.register import body_tips, scan_tips

    config = RegistrationConfig()
    tips = body_tips(body, config)
    assert len(tips) == 5
    weights = body.skinning_weights[tips]  # (5, J): the bone each tip hangs from
    bones = {body.bone_names[int(i)] for i in weights.argmax(1)}
    assert any("Foot" in b or "Toe" in b for b in bones) and any("Head" in b for b in bones)
    rotvec = torch.zeros(1, body.num_bones, 3)
    rotvec[0, body.bone_index("LeftArm"), 2] = -1.2  # left arm forward
    rotvec[0, body.bone_index("RightForeArm"), 1] = 1.0  # right elbow bent
    rotvec[0, body.bone_index("LeftUpLeg"), 0] = -0.8  # left thigh forward
    rotvec[0, body.bone_index("LeftLeg"), 0] = 1.0  # left knee bent
    verts = body.posed_vertices(body.neutral_betas(), rotvec)[0].numpy()
    samples = np.asarray(trimesh.Trimesh(verts, body.faces.numpy(), process=False).sample(20000, seed=0))
    found = scan_tips(samples, config)
    assert len(found) == 5
    gap = np.linalg.norm(found[:, None] - verts[tips.numpy()][None], axis=-1)
    # Within 1-2 cm at the hands and feet; the crown is a flat dome whose farthest point moves a
    # few cm with the centre (6.4 cm here).
    assert np.all(gap.min(1) < 0.08) and sorted(gap.argmin(1).tolist()) == [0, 1, 2, 3, 4]
    assert np.sort(gap.min(1))[3] < 0.02


def test_tips_term_is_zero_at_the_tips_and_grows_with_the_gap():
    from gdna_cli.fit.register import tips_term

    scan = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    body = torch.stack([scan[[1, 0, 2]], scan + 0.05, scan + 0.3, scan[[0, 0, 0]]])  # (4, 3, 3)
    t = tips_term(body, scan, 0.1)
    assert float(t[0]) == 0.0  # same points in another order
    assert 0 < float(t[1]) < float(t[2]) < 1.0
    # all body tips on one scan tip: one of them matches it, the other two scan tips are far
    assert abs(float(t[3]) - 2 / 3 * (1 / 1.01)) < 1e-5  # GM(1 m, 0.1) = 1 / 1.01
    assert float(tips_term(body[:1], scan[:2], 0.1)[0]) == 0.0  # a body tip without a scan tip is free
    # within the tolerance a gap is free (a shoe's toe ahead of the foot's); beyond it, it costs
    # what the gap less the tolerance costs
    loose = tips_term(body, scan, 0.1, tolerance=0.1)
    assert float(loose[1]) == 0.0
    near = 0.3 * 3 ** 0.5 - 0.1  # the (0.3, 0.3, 0.3) offset less the tolerance
    assert abs(float(loose[2]) - near**2 / (near**2 + 0.01)) < 1e-5


def test_mesh_graph_edges_are_symmetric_lengths():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0]])
    g = mesh_graph(v, np.array([[0, 1, 2]])).toarray()
    assert np.allclose(g, g.T) and np.isclose(g[0, 1], 1.0) and np.isclose(g[0, 2], 2.0)
    assert np.isclose(g[1, 2], np.sqrt(5))
