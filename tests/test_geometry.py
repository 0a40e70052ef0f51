import numpy as np
import trimesh

from gdna_cli.geometry import inside, winding_numbers


def test_inside_sphere_and_robust_to_a_hole():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    pts = np.array([[0, 0, 0], [0.5, 0.2, -0.1], [1.5, 0, 0], [0, 0, -2.0]])
    assert inside(sphere.vertices, sphere.faces, pts).tolist() == [True, True, False, False]
    # Remove a few faces: ray parity would break, winding numbers stay close to 1 inside.
    holed = sphere.faces[10:]
    w = winding_numbers(sphere.vertices, holed, pts)
    assert w[0] > 0.9 and w[1] > 0.8 and abs(w[2]) < 0.1
