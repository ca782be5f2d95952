import numpy as np
import pytest
import trimesh

from spinereport.models import MeshError, VertebraModel, body_frame, load_mesh, mesh_edges


def _vertebra_like():
    """A thick body (box 40x30x25 mm centred at (0, 10, 0)) with a thin posterior arch
    and spinous rod: the body centroid is (0, 10, 0)."""
    body = trimesh.creation.box(extents=(40, 30, 25))
    body.apply_translation((0, 10, 0))
    ped_l = trimesh.creation.box(extents=(6, 14, 8))
    ped_l.apply_translation((-12, -11, 0))
    ped_r = trimesh.creation.box(extents=(6, 14, 8))
    ped_r.apply_translation((12, -11, 0))
    lamina = trimesh.creation.box(extents=(30, 5, 8))
    lamina.apply_translation((0, -20, 0))
    spine = trimesh.creation.box(extents=(5, 30, 8))
    spine.apply_translation((0, -37, -3))
    parts = [body, ped_l, ped_r, lamina, spine]
    # a closed surface per part is enough here: body_frame voxelises the union
    return trimesh.util.concatenate(parts)


def test_body_frame_finds_the_body_centroid():
    m = _vertebra_like()
    F = body_frame(m.vertices, m.faces, voxel_mm=0.5)
    np.testing.assert_allclose(F[:3, :3], np.eye(3))
    np.testing.assert_allclose(F[:3, 3], [0, 10, 0], atol=0.6)
    # the centroid of the whole solid is well behind the body: the posterior part was removed
    assert m.center_mass[1] < 8


def test_body_frame_on_real_anatomy_matches_the_true_frames(lumbar_eos_case):
    """On the CT models of the real mean lumbar shapes, the body centroid lies where the
    simulator's frames put it (found on the true shapes)."""
    case, _ = lumbar_eos_case
    for lv in ("L2", "L3", "L4"):
        m = case.models[lv]
        V_ct = m.vertices @ m.frame_ct[:3, :3].T + m.frame_ct[:3, 3]
        F = body_frame(V_ct, m.faces)
        assert np.linalg.norm(F[:3, 3] - m.frame_ct[:3, 3]) < 2.0, lv


def test_mesh_edges_of_a_closed_mesh():
    m = trimesh.creation.icosphere(subdivisions=2)
    E, EF = mesh_edges(m.faces)
    assert len(E) == len(m.faces) * 3 // 2
    # every edge's two faces both hold its two vertices
    for (a, b), (f0, f1) in zip(E[:50], EF[:50]):
        assert {a, b} <= set(m.faces[f0]) and {a, b} <= set(m.faces[f1])


def test_mesh_edges_of_a_closed_mesh_are_its_edges_in_low_high_order():
    """The compiled path gives the edges sorted by (low, high) vertex, stably, with the
    two faces beside each in the order the faces' edges are listed (as the general path)."""
    rng = np.random.default_rng(5)
    m = trimesh.creation.icosphere(subdivisions=3)
    F = m.faces[rng.permutation(len(m.faces))]
    F = np.roll(F, rng.integers(0, 3), axis=1)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    fid = np.tile(np.arange(len(F)), 3)
    lo, hi = e.min(axis=1), e.max(axis=1)
    o = np.lexsort((hi, lo))
    E, EF = mesh_edges(F)
    assert np.array_equal(E, np.column_stack([lo, hi])[o][0::2])
    assert np.array_equal(EF, np.column_stack([fid[o][0::2], fid[o][1::2]]))


def test_mesh_edges_rejects_open_mesh():
    m = trimesh.creation.icosphere(subdivisions=1)
    with pytest.raises(MeshError, match="not shared by exactly two"):
        mesh_edges(m.faces[1:])


def test_load_mesh_turns_inside_out_surfaces(tmp_path):
    m = trimesh.creation.box(extents=(1, 2, 3))
    m.faces = m.faces[:, ::-1]
    path = tmp_path / "L1.ply"
    m.export(path)
    V, F = load_mesh(path)
    assert trimesh.Trimesh(V, F).volume > 0


def test_decimated_model_stays_closed():
    m = trimesh.creation.icosphere(subdivisions=5)
    vm = VertebraModel("L1", np.asarray(m.vertices) * 20, np.asarray(m.faces))
    d = vm.decimated(1000)
    assert len(d.faces) <= 1100
    mesh_edges(d.faces)        # raises when not closed
    assert trimesh.Trimesh(d.vertices, d.faces).is_watertight


def test_body_frame_on_simulated_cervical_and_thoracic(tmp_path):
    """Cervical lateral masses and upper-thoracic pedicles are thick: they must not stay
    joined to the body (the simulator knows the true body centroid)."""
    import json

    from spinereport.sim.simulate import simulate_case

    case = simulate_case(tmp_path / "c", modality="eos", levels="C3-T1", seed=5, pixel_mm=0.7)
    frames = json.loads((case / "frames.json").read_text())
    for lv in ("C3", "C5", "T1"):
        V, F = load_mesh(case / "models" / f"{lv}.stl")
        F_est = body_frame(V, F)
        assert np.linalg.norm(F_est[:3, 3] - np.asarray(frames[lv])[:3, 3]) < 1.5, lv


def test_pinched_edges_are_paired_only_when_asked():
    """Two tetrahedra sharing one edge (as decimation sometimes leaves two sheets): the
    strict table refuses it; the paired one lists the edge twice, each time with one face
    running along it each way, and every other edge once."""
    a = trimesh.creation.box(extents=(1, 1, 1))
    tet = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.5], [0, -1, 0.5]], float)
    V = np.r_[tet, [[0, 1, -0.5], [0, -1, -0.5]]]
    # tetra 1: vertices 0 1 2 3; tetra 2: 0 1 4 5 (the edge 0-1 shared)
    t1 = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])[:, ::-1]
    t2 = np.array([[0, 1, 4], [0, 5, 1], [0, 4, 5], [1, 5, 4]])
    F = np.r_[t1, t2]
    del a
    with pytest.raises(MeshError):
        mesh_edges(F)
    assert trimesh.Trimesh(V, t1).volume > 0 and trimesh.Trimesh(V, t2).volume > 0   # outward
    for vertices in (None, V):
        E, EF = mesh_edges(F, pair_pinched=True, vertices=vertices)
        assert len(E) == 12
        shared = np.flatnonzero((np.sort(E, axis=1) == [0, 1]).all(axis=1))
        assert len(shared) == 2
        for k in shared:
            f0, f1 = F[EF[k, 0]], F[EF[k, 1]]
            runs = [any((f[i], f[(i + 1) % 3]) == (0, 1) for i in range(3)) for f in (f0, f1)]
            assert runs[0] != runs[1]
    # with the vertices, each pair is one tetrahedron's two faces (its sheet)
    assert sorted(sorted((EF[k] >= 4).tolist()) for k in shared) == [[False, False], [True, True]]


def test_a_model_pinched_at_an_edge_is_read_and_its_silhouette_is_exact(tmp_path):
    """Two tetrahedra sharing an edge, from a file: accepted as closed, and seen along the
    shared edge's normal plane its outline is the union of the two triangles' outlines."""
    from spinereport.geometry import PinholeView
    from spinereport.silhouette import outline_distances

    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.5], [0, -1, 0.5], [0, 1, -0.5], [0, -1, -0.5]], float) * 10
    F = np.r_[np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])[:, ::-1],
              [[0, 1, 4], [0, 5, 1], [0, 4, 5], [1, 5, 4]]]
    path = tmp_path / "pinched.stl"
    trimesh.Trimesh(V, F, process=False).export(path)
    V2, F2 = load_mesh(path)
    assert len(F2) == 8
    m = VertebraModel("L1", V2, F2)
    E, EF = m.edges
    # orthographic along +X (column = Y, row = -Z): each tetrahedron is a triangle
    cam = PinholeView(np.array([[0, 1.0, 0, 0], [0, 0, -1.0, 0], [0, 0, 0, 1.0]]))
    uv = cam.project(m.vertices)
    # (0, -2) is inside the upper triangle, 1 px below its top edge z = 5 (row -5)... its
    # nearest outline is the top edge; (0, 0) is the shared apex region
    d = outline_distances(uv, m.faces, E, EF, [[0.0, -4.0], [0.0, 6.0], [12.0, -5.0]], up=4)
    np.testing.assert_allclose(d, [1.0, 1.0, 2.0], atol=1e-6)


def test_decimated_copies_of_simulated_models_are_decimated(tmp_path):
    """Marching-cubes models decimate with a few pinched edges; the copy must still be
    the decimated one (the full model in the coarse stage cost 2-5x)."""
    from spinereport.sim.simulate import simulate_case

    case_dir = tmp_path / "c"
    simulate_case(case_dir, modality="eos", levels="T7-T9", seed=1000, mode="phantom")
    from spinereport.case import read_case

    case = read_case(case_dir)
    pinched = 0
    for lv, m in case.models.items():
        d = m.decimated(4000)
        assert len(d.faces) <= 4400, lv
        E, EF = d.edges
        assert len(E) >= 1.5 * len(d.faces)
        try:
            mesh_edges(d.faces)
        except MeshError:
            pinched += 1
    assert pinched, "no model pinched: the case no longer tests the pairing"


def test_edge_order_is_the_stable_sort_by_low_then_high_vertex():
    from spinereport._kernels import edge_order

    rng = np.random.default_rng(2)
    lo = rng.integers(0, 50, 3000)
    hi = lo + rng.integers(0, 6, 3000)                  # many repeats, as the edges of faces
    want = np.lexsort((hi, lo))                         # stable: ties keep their order
    assert np.array_equal(edge_order(lo, hi, int(hi.max()) + 1), want)


def test_binary_stl_read_directly_gives_trimeshs_arrays(tmp_path):
    """The direct binary STL reader merges vertices as trimesh does: the same vertices, in
    the same order, and the same faces; inside-out files are turned; open ones refused."""
    import trimesh

    from spinereport import models as M
    from synthetic import blob_mesh

    V, F = blob_mesh(subdivisions=3)
    path = tmp_path / "blob.stl"
    trimesh.Trimesh(V + [3.0, -2.0, 150.0], F, process=False).export(str(path))
    inside_out = tmp_path / "inside-out.stl"
    trimesh.Trimesh(V, F[:, ::-1], process=False).export(str(inside_out))
    for p in (path, inside_out):
        got = M.load_mesh(p)
        mesh = trimesh.load(str(p), force="mesh", process=True)
        want_F = np.asarray(mesh.faces) if mesh.volume > 0 else np.asarray(mesh.faces)[:, ::-1]
        np.testing.assert_array_equal(got[0], np.asarray(mesh.vertices))
        np.testing.assert_array_equal(got[1], want_F)
    open_mesh = tmp_path / "open.stl"
    trimesh.Trimesh(V, F[:-3], process=False).export(str(open_mesh))
    with pytest.raises(M.MeshError, match="not closed"):
        M.load_mesh(open_mesh)
    assert M._binary_stl(tmp_path / "missing.stl") is None
