"""Occluder meshes: presets, pose, rotation, mesh files, validation."""

import warnings

import numpy as np
import pytest
import torch

from torchperiscope._checks import PeriscopeError
from torchperiscope.occluders import (
    axis_angle_to_matrix,
    card,
    card_with_bar,
    chair,
    from_polygons,
    load_mesh,
)


def test_card_reference_is_lower_left_corner():
    V = card(0.05).vertices(torch.tensor([[0.52, 0.57, 0.30]], dtype=torch.float64))[0, 0]
    assert V[:, 0].min() == 0.52 and V[:, 2].min() == 0.30
    torch.testing.assert_close(V[:, 0].max(), torch.tensor(0.57, dtype=torch.float64))
    assert bool((V[:, 1] == 0.57).all())


def test_bar_reaches_the_floor_for_any_pose():
    occ = card_with_bar(0.075)
    for z in (0.1, 0.3):
        V = occ.vertices(torch.tensor([[0.4, 0.5, z]], dtype=torch.float64))[0]
        bar = V[1]
        assert float(bar[:, 2].min()) == 0.0 and abs(float(bar[:, 2].max()) - z) < 1e-12
        torch.testing.assert_close(bar[:, 0].mean(), torch.tensor(0.4 + 0.0375, dtype=torch.float64))
        assert abs(float(bar[:, 0].max() - bar[:, 0].min()) - 0.0055) < 1e-12


def test_chair_has_twelve_plates_with_seat_at_reference():
    occ = chair()
    assert occ.n_faces == 12 and not occ.is_axis_aligned_rectangles()
    V = occ.vertices(torch.tensor([[0.5, 0.6, 0.2]], dtype=torch.float64))[0]
    assert abs(float(V[..., 0].min()) - 0.5) < 1e-12 and abs(float(V[..., 1].min()) - 0.6) < 1e-12
    assert abs(float(V[..., 2].max()) - 0.275) < 1e-12 and float(V[..., 2].min()) == 0.0


def test_edge_axes_mark_the_axis_parallel_shadow_edges():
    """Under translation, fronto-parallel rectangles (legs to the floor included) have only vertical
    ("u") and horizontal ("v") shadow edges; a seat plate (constant z) only its two x-edges."""
    axes = chair().edge_axes()
    assert len(axes) == 12 and all(len(a) == 4 for a in axes)
    assert sorted(map(sorted, axes[2:])) == [["u", "u", "v", "v"]] * 10
    assert [sorted(a, key=str) for a in axes[:2]] == [[None, None, "v", "v"]] * 2
    assert card(0.05).edge_axes()[0] in (("u", "v", "u", "v"), ("v", "u", "v", "u"))
    tilted = from_polygons([[[0, 0.5, 0], [0.1, 0.52, 0], [0.1, 0.52, 0.1], [0, 0.5, 0.1]]])
    assert sorted(tilted.edge_axes()[0], key=str) == [None, None, "u", "u"]


def test_rotation_is_orthonormal_and_differentiable():
    r = torch.tensor(
        [[0.3, -0.2, 0.5], [0.0, 0.0, 0.0], [1e-6, 0.0, 0.0]], dtype=torch.float64, requires_grad=True
    )
    R = axis_angle_to_matrix(r)
    eye = torch.eye(3, dtype=torch.float64).expand(3, 3, 3)
    torch.testing.assert_close(R @ R.transpose(1, 2), eye)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(3, dtype=torch.float64))
    assert torch.autograd.gradcheck(axis_angle_to_matrix, (r,))
    # a quarter turn about z maps x to y
    Rz = axis_angle_to_matrix(torch.tensor([[0, 0, np.pi / 2]], dtype=torch.float64))[0]
    torch.testing.assert_close(
        Rz @ torch.tensor([1.0, 0, 0], dtype=torch.float64), torch.tensor([0.0, 1, 0], dtype=torch.float64)
    )
    # one unbatched axis-angle (3,) gives one matrix (3, 3); other shapes are refused
    torch.testing.assert_close(axis_angle_to_matrix(r[0].detach()), R[0].detach())
    with pytest.raises(PeriscopeError, match=r"axis-angle: expected shape \(B, 3\).*got \(2, 2\)"):
        axis_angle_to_matrix(torch.zeros(2, 2))


def test_absurd_rotation_angles_are_refused_not_nan():
    occ = card(0.05)
    pose = torch.tensor([[0.5, 0.5, 0.3, 0.0, 0.0, 1000.0]])  # float32, the largest angle accepted
    assert bool(torch.isfinite(occ.vertices(pose)).all())
    for angle in (1000.5, 1e20):  # 1e20 rad squared overflows float32: the rotation would be NaN
        pose[0, 5] = angle
        with pytest.raises(
            PeriscopeError, match=r"pose: rotation angle of .* rad .*expected at most 1000 rad"
        ):
            occ.vertices(pose)


def test_pose_rotation_about_reference_point():
    occ = card(0.1)
    p = torch.tensor([[0.2, 0.5, 0.1, 0.0, 0.0, np.pi / 2]], dtype=torch.float64)
    V = occ.vertices(p)[0, 0]
    # the reference corner stays put; the card now lies in the plane x = 0.2
    assert bool((V[:, 0] - 0.2).abs().max() < 1e-12)
    assert any(torch.allclose(v, torch.tensor([0.2, 0.5, 0.1], dtype=torch.float64)) for v in V)


def _write_obj(path, verts, faces):
    with open(path, "w") as f:
        for v in verts:
            f.write("v {} {} {}\n".format(*v))
        for fc in faces:
            f.write("f {} {} {}\n".format(*(i + 1 for i in fc)))


def test_load_mesh_merges_coplanar_triangles_and_drops_degenerate(tmp_path):
    verts = [[0.4, 0.5, 0.2], [0.5, 0.5, 0.2], [0.5, 0.5, 0.3], [0.4, 0.5, 0.3], [0.45, 0.5, 0.25]]
    faces = [[0, 1, 2], [0, 2, 3], [0, 4, 2]]  # the third is degenerate (collinear)
    _write_obj(tmp_path / "card.obj", verts, faces)
    occ = load_mesh(tmp_path / "card.obj")
    assert occ.n_faces == 1 and int(occ.valid.sum()) == 4 and occ.is_axis_aligned_rectangles()
    V = occ.vertices(torch.zeros(1, 3, dtype=torch.float64))[0, 0]
    torch.testing.assert_close(V.amin(0), torch.tensor([0.4, 0.5, 0.2], dtype=torch.float64))


def test_load_mesh_of_a_box_keeps_six_faces(tmp_path):
    import trimesh

    box = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    box.apply_translation([0.5, 0.5, 0.2])
    box.export(tmp_path / "box.stl")
    occ = load_mesh(tmp_path / "box.stl")
    assert occ.n_faces == 6 and bool((occ.valid.sum(1) == 4).all())


def test_load_mesh_errors(tmp_path):
    with pytest.raises(PeriscopeError, match="no such file"):
        load_mesh(tmp_path / "missing.obj")
    (tmp_path / "bad.stl").write_bytes(b"\x00garbage\xff" * 3)
    with pytest.raises(PeriscopeError, match="bad.stl"):
        load_mesh(tmp_path / "bad.stl")
    (tmp_path / "empty.obj").write_text("# nothing\n")
    with pytest.raises(PeriscopeError, match="empty.obj"):
        load_mesh(tmp_path / "empty.obj")


def test_from_polygons_rejects_bad_polygons():
    """The visibility code needs planar convex polygons: a non-convex one (which sorting around the
    centroid would turn into a self-intersecting one), a non-planar one, non-finite vertices and
    floor flags that do not match the vertices are refused, naming the polygon."""
    tri = [[0, 0, 0], [0.1, 0, 0], [0, 0, 0.1]]
    arrow = [[0, 0, 0], [0.1, 0, 0], [0.02, 0, 0.02], [0, 0, 0.1]]  # reflex vertex at (0.02, 0.02)
    with pytest.raises(PeriscopeError, match="occluder: polygon 1 is not convex"):
        from_polygons([tri, arrow])
    from_polygons([arrow[:3], [arrow[0], arrow[2], arrow[3]]])  # its two convex triangles are fine
    with pytest.raises(PeriscopeError, match="occluder: polygon 0 is not planar"):
        from_polygons([[[0, 0, 0], [0.1, 0, 0], [0.1, 0.05, 0.1], [0, 0, 0.1]]])
    with pytest.raises(PeriscopeError, match="occluder: polygon 0 has non-finite vertex coordinates"):
        from_polygons([[[0, 0, 0], [0.1, 0, 0], [0, 0, float("nan")]]])
    with pytest.raises(PeriscopeError, match=r"expected one flag per vertex \(3\) for polygon 0"):
        from_polygons([tri], floor=[[True]])
    with pytest.raises(PeriscopeError, match="occluder.floor: expected flags for 2 polygons, got 1"):
        from_polygons([tri, tri], floor=[[False] * 3])
    # collinear vertices (a midpoint on an edge) and float32 rounding still count as convex and planar
    mid = [[0.4, 0.5, 0.2], [0.45, 0.5, 0.2], [0.5, 0.5, 0.2], [0.5, 0.5, 0.3], [0.4, 0.5, 0.3]]
    assert from_polygons([np.float32(mid)]).n_faces == 1


def test_load_mesh_keeps_the_triangles_of_a_slightly_bent_quad(tmp_path):
    """trimesh groups two triangles 0.1 mm out of plane into one facet; they are not planar, so they
    stay two triangles instead of a non-planar polygon."""
    verts = [[0.4, 0.5, 0.2], [0.5, 0.5, 0.2], [0.5, 0.5001, 0.3], [0.4, 0.5, 0.3]]
    _write_obj(tmp_path / "bent.obj", verts, [[0, 1, 3], [1, 2, 3]])
    assert load_mesh(tmp_path / "bent.obj").n_faces == 2


def test_load_mesh_finds_surfaces_normals_and_warns_of_folds(tmp_path):
    """A closed box: one surface of six quads with outward normals (each points away from the
    centre), no warning; an open card: no normals; a card as two triangles of opposite sides (a
    double-sided sheet) and a fan-triangulated concave L: warned; a cylinder: no warning."""
    import trimesh

    trimesh.creation.box(extents=(0.05, 0.01, 0.05)).apply_translation((0.5, 0.5, 0.3)).export(
        tmp_path / "box.stl"
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        box = load_mesh(tmp_path / "box.stl")
    assert box.n_faces == 6 and box.groups.tolist() == [0] * 6
    centre = box.polygons[box.valid].mean(0)
    out = ((box.polygons[:, 0] - centre) * box.normals).sum(-1)
    assert bool((out > 0).all()) and torch.allclose(
        box.normals.norm(dim=-1), torch.ones(6, dtype=torch.float64)
    )
    (tmp_path / "card.obj").write_text("v 0 0.5 0\nv 0.05 0.5 0\nv 0.05 0.5 0.05\nv 0 0.5 0.05\nf 1 2 3 4\n")
    assert load_mesh(tmp_path / "card.obj").normals is None
    (tmp_path / "two.obj").write_text("v 0 0.5 0\nv 0.05 0.5 0\nv 0.05 0.5 0.05\nf 1 2 3\nf 3 2 1\n")
    with pytest.warns(UserWarning, match=r"two.obj: \d pair\(s\) of neighbouring faces lie folded"):
        assert load_mesh(tmp_path / "two.obj").n_faces == 2
    # a concave hexagon (an L) that the reader fan-triangulates from a vertex that does not see it
    # whole: overlapping triangles of opposite windings, the area of the full square
    L = [(0.5, 0.3), (0.55, 0.3), (0.55, 0.325), (0.525, 0.325), (0.525, 0.35), (0.5, 0.35)]
    order = [1, 2, 3, 4, 5, 0]  # from (0.55, 0.3), whose fan covers the full square
    text = "".join(f"v {x} 0.57 {z}\n" for x, z in L) + "f " + " ".join(str(i + 1) for i in order) + "\n"
    (tmp_path / "L.obj").write_text(text)
    with pytest.warns(
        UserWarning, match=r"L.obj: \d pair\(s\) of neighbouring faces lie folded onto each other"
    ):
        load_mesh(tmp_path / "L.obj")
    # a cylinder (a 0.02 m rod, 32 sections): its caps merge into 32-gons (covered exactly by the
    # box kernel: test_visibility.py), its sides into 32 quads; 128 oblique edges: not many (the
    # scanlines' cost is each edge's pixels), nor an 80-face icosphere's 224 of 240
    trimesh.creation.cylinder(radius=0.01, height=0.1, sections=32).apply_translation((0.5, 0.5, 0.3)).export(
        tmp_path / "rod.stl"
    )
    trimesh.creation.icosphere(1, 0.03).apply_translation((0.5, 0.5, 0.3)).export(tmp_path / "ico.stl")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rod = load_mesh(tmp_path / "rod.stl")
        load_mesh(tmp_path / "ico.stl")
    # a 1280-face icosphere: 3776 oblique edges, 2 s per soft transport on the search model: warned
    trimesh.creation.icosphere(3, 0.03).apply_translation((0.5, 0.5, 0.3)).export(tmp_path / "ico3.stl")
    with pytest.warns(UserWarning, match=r"ico3.stl: 3776 of its edges cast oblique shadow edges"):
        load_mesh(tmp_path / "ico3.stl")
    assert sorted(int(v) for v in rod.valid.sum(1)) == [4] * 32 + [32, 32]
